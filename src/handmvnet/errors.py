"""Typed exceptions. Every user-facing failure is one of these, with a one-line message.

The CLI turns them into ``handmvnet: error: <message>`` and exit status 2; the API raises them as they
are, so callers can catch :class:`HandMvNetError` (or the matching built-in base class).
"""

from __future__ import annotations

from pathlib import Path


class HandMvNetError(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(HandMvNetError, ValueError):
    """Bad user input: a missing file, wrong keys or shapes, non-finite values, and so on.

    ``path`` names the offending file when there is one; the message then starts with it.
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.reason = message
        super().__init__(f"{path}: {message}" if path is not None else message)


class ConfigError(InputError):
    """A configuration that cannot be used (unknown key, wrong type, missing path)."""


class GeometryError(InputError):
    """Invalid camera geometry (singular or non-rigid transform, bad intrinsics)."""


class DatasetError(InputError):
    """A dataset tree that is missing, truncated or corrupt."""


class UnsafePickleError(InputError):
    """A pickle asked for a class outside the allow-list; nothing from it was executed."""


class OfflineError(HandMvNetError, RuntimeError):
    """Something (pretrained weights) would need the network, which is not available."""
