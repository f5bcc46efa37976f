"""evohil: hardware-in-the-loop evolution server for real robots."""

from server.version import __version__ as __version__  # the distribution's version, kept beneath the server and the CLI alike
