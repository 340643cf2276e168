"""Exception tree of mlsstream.

Every exception also subclasses the builtin a caller would naturally catch
(``ValueError`` for bad arguments and data, ``OSError`` for devices,
``ImportError`` for a missing optional dependency).
"""

from __future__ import annotations


class MlsStreamError(Exception):
    """Base class of all mlsstream errors."""


class ConfigError(MlsStreamError, ValueError):
    """A parameter or configuration value breaks its rule; the message names both."""


class InputError(MlsStreamError, ValueError):
    """Input data cannot be used at all (file missing columns, empty, unreadable).

    ``source`` and ``line`` locate the problem when known.
    """

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None):
        self.source = source
        self.line = line
        where = ""
        if source is not None:
            where = f"{source}:{line}: " if line is not None else f"{source}: "
        super().__init__(f"{where}{message}")


class FrameError(MlsStreamError, ValueError):
    """A malformed record; raised only by decoders in ``strict`` mode, otherwise counted."""


class SourceError(MlsStreamError, OSError):
    """A device or bus failed (wraps ``SerialException``, ``CanError``, ``OSError``)."""


class AdapterUnavailableError(MlsStreamError, ImportError):
    """An optional dependency is missing; the message names the extra to install."""

    def __init__(self, what: str, extra: str):
        self.extra = extra
        super().__init__(f"{what} needs the optional extra: pip install 'mlsstream[{extra}]'")
