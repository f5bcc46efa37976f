"""Domain errors.  server/app.py maps each class to an HTTP status, in one place."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class; ``str(error)`` is the message shown to the client."""


class NotFound(ServiceError):
    pass


class Unauthenticated(ServiceError):
    """No token, or a token that matches no one."""


class Forbidden(ServiceError):
    """A valid token that may not do this (wrong role, another robot's lease)."""


class Conflict(ServiceError):
    """The request is well-formed but contradicts the current state (stale lease, run finished)."""


class InvalidInput(ServiceError):
    """Well-formed JSON whose values make no sense (fitness out of range, bad genome)."""
