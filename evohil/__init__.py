"""evohil: hardware-in-the-loop evolution server for real robots."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("evohil")  # the installed distribution's own metadata
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0.0.0+unknown"
