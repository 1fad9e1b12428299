"""One exception tree for nullguard: every error we raise on purpose is a `NullguardError`."""

from __future__ import annotations


class NullguardError(Exception):
    """Base class of every error nullguard raises on purpose."""


class ModelError(NullguardError):
    """A robot model could not be built or queried (missing URDF, unknown frame or joint)."""


class InputError(NullguardError, ValueError):
    """An input array or value is malformed: wrong length, NaN / inf, out of range."""


class ConfigError(NullguardError, ValueError):
    """A configuration or scenario is invalid; the message names the offending field."""


class WireError(NullguardError, ValueError):
    """A wire message could not be decoded or does not follow its schema; `reason` says why
    in one word (one of `detector.wire.REASONS`) so that services can count by cause."""

    def __init__(self, message: str, reason: str = "schema") -> None:
        super().__init__(message)
        self.reason = reason
