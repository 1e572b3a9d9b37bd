"""Exceptions raised by sufleca.

Invalid input (a missing file, a wrong shape, NaN intrinsics, an empty mesh, an unknown config key)
raises a subclass of :class:`SuflecaError` whose message is one line naming the file, field or value.
Valid input that merely cannot be aligned never raises: it gives an ``AlignmentResult`` with a
failure status. The command line turns a ``SuflecaError`` into exit code 2 and that one line.
"""

from __future__ import annotations


class SuflecaError(ValueError):
    """Base class: invalid input or configuration, with a one-line message."""


class InputError(SuflecaError):
    """An input array, file or value is invalid (shape, dtype, range, missing, unreadable)."""


class ConfigError(SuflecaError):
    """A configuration has an unknown key or an invalid value."""


class StaleCacheError(SuflecaError):
    """A cached artefact (render pool, index) was built with other weights, views or settings."""


class RenderError(SuflecaError):
    """No usable rendering backend, or a rendering call failed."""
