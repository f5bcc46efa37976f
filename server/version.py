"""The installed distribution's version: the server's OpenAPI and /healthz, and ``evohil --version`` (``evohil`` re-exports it).

It lives here, beneath both, so that the server does not import the CLI's package.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("evohil")  # the installed distribution's own metadata
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0.0.0+unknown"
