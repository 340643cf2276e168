"""Sources: what the pipeline reads samples from, and the URL scheme registry.

A source is named by a URL-like string ``SCHEME:SPEC``, for example
``serial:/dev/ttyUSB0?protocol=polhemus&baudrate=115200``.  The scheme picks
an ``open_url(spec) -> Source`` factory by a lazy ``"module:attr"`` string, so
the core never imports an adapter (or its optional dependency) until asked.
Third-party packages add schemes through the entry-point group
``mlsstream.sources``.
"""

from __future__ import annotations

import importlib
import re
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable
from urllib.parse import parse_qsl

from mlsstream.errors import ConfigError
from mlsstream.sample import Sample


@dataclass
class SourceStats:
    """Counters every source keeps, so that every record is accounted for.

    ``received == good + sum(rejected.values())`` holds at all times.
    ``reconnects`` counts reopened devices, ``clock_restarts`` device clocks that
    restarted and were re-based (see :class:`adapters.framing.TimeGate`).
    """

    received: int = 0
    good: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    reconnects: int = 0
    clock_restarts: int = 0

    def accept(self) -> None:
        """Count one good record."""
        self.received += 1
        self.good += 1

    def reject(self, reason: str) -> None:
        """Count one rejected record under ``reason`` (a short snake_case word)."""
        self.received += 1
        self.rejected[reason] += 1


@runtime_checkable
class Source(Protocol):
    """An iterable of samples with counters and a ``close()``.

    Optional: ``tracker_ids``, the frozenset of tracker ids the source will yield when
    it knows them before it is read (a recording does; a live device usually
    does not), so that :func:`mlsstream.pipeline.run` can refuse sources whose
    ids clash before it reads anything.
    """

    stats: SourceStats

    def __iter__(self) -> Iterator[Sample]: ...

    def close(self) -> None: ...


#: Built-in schemes: name -> "module:factory".  Each factory takes the SPEC part.
SCHEMES: dict[str, str] = {
    "serial": "adapters.serialport:open_url",
    "can": "adapters.canbus:open_url",
    "replay": "adapters.replay:open_url",
}


def scheme_registry(builtin: Mapping[str, str], group: str) -> dict[str, str]:
    """``builtin`` schemes plus those of the entry-point ``group`` (built-ins win a clash).

    Parameters
    ----------
    builtin : mapping
        Scheme name -> ``"module:factory"``.
    group : str
        Entry-point group, e.g. ``"mlsstream.sources"``.
    """
    schemes = dict(builtin)
    for ep in entry_points(group=group):
        schemes.setdefault(ep.name, ep.value)
    return schemes


def load_factory(target: str) -> Callable[[str], Any]:
    """Import and return the factory named by ``"module:attr"`` (a registry value).

    Raises
    ------
    AdapterUnavailableError
        Importing the module needs an optional dependency that is not installed.

    Examples
    --------
    >>> load_factory("mlsstream.sources:open_source").__name__
    'open_source'
    """
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def source_registry() -> dict[str, str]:
    """Built-in source schemes plus those of the entry-point group ``mlsstream.sources``."""
    return scheme_registry(SCHEMES, "mlsstream.sources")


_registry = source_registry  # the name used before it was public


def resolve(scheme: str) -> Callable[[str], Source]:
    """Return the ``open_url`` factory registered for ``scheme``."""
    schemes = source_registry()
    if scheme not in schemes:
        known = ", ".join(sorted(schemes))
        raise ConfigError(f"source scheme must be one of {known}, got {scheme!r}")
    return load_factory(schemes[scheme])


def open_source(url: str) -> Source:
    """Open a source named by ``SCHEME:SPEC``.

    Raises
    ------
    ConfigError
        The URL has no scheme, or the scheme is unknown.
    AdapterUnavailableError
        The adapter's optional dependency is not installed.
    """
    scheme, sep, spec = url.partition(":")
    if not sep:
        raise ConfigError(f"source must look like SCHEME:SPEC (e.g. replay:walk.csv), got {url!r}")
    return resolve(scheme)(spec)


#: The rule for a tracker id given by a user (a ``tracker=`` option): it must survive
#: every sink (CSV ids, OSC ``trackers=ID:SLOT`` maps, LSL stream names).
TRACKER_ID = re.compile(r"[A-Za-z0-9_.:\-]{1,32}")


def check_tracker_name(name: str, *, what: str = "tracker") -> str:
    """Return ``name`` if it is a valid user-given tracker id, else raise.

    Parameters
    ----------
    name : str
        The value of a ``tracker=`` option.
    what : str
        Named in the error message.

    Raises
    ------
    ConfigError
        ``name`` is not 1 to 32 letters, digits or ``_.:-``.

    Examples
    --------
    >>> check_tracker_name("left_hand")
    'left_hand'
    """
    if not TRACKER_ID.fullmatch(name):
        raise ConfigError(f"{what} must be 1 to 32 letters, digits or _.:- (e.g. left), got {name!r}")
    return name


_KIND_WORDS: dict[object, str] = {
    float: "a number",
    int: "an integer",
    bool: "a boolean (1/0, true/false, yes/no, on/off)",
}


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(text)


def parse_options(
    spec: str, allowed: Mapping[str, Callable[[str], Any]], *, what: str = "URL"
) -> tuple[str, dict[str, Any]]:
    """Split ``PATH?key=value&...`` into the path and converted options.

    Parameters
    ----------
    spec : str
        The part of a source or sink URL after ``SCHEME:``.
    allowed : mapping
        Option name -> converter (``float``, ``int``, ``str``, or ``bool``,
        which accepts 1/0, true/false, yes/no, on/off).
    what : str
        Named in error messages, e.g. ``"replay source"``.

    Raises
    ------
    ConfigError
        The options are not ``key=value`` pairs, or an option is unknown,
        repeated, or its value does not convert.

    Examples
    --------
    >>> parse_options("walk.csv?speed=2", {"speed": float})
    ('walk.csv', {'speed': 2.0})
    """
    path, _, query = spec.partition("?")
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:  # a field without "=" ("?speed"): urllib's error, with a traceback
        raise ConfigError(
            f"{what} options must look like key=value&key=value, got {query!r}"
        ) from None
    options: dict[str, Any] = {}
    for key, value in pairs:
        if key not in allowed:
            known = ", ".join(sorted(allowed)) or "none"
            raise ConfigError(f"{what} option {key!r} is unknown (known: {known})")
        if key in options:
            raise ConfigError(f"{what} option {key!r} is given twice")
        convert = allowed[key]
        try:
            options[key] = _parse_bool(value) if convert is bool else convert(value)
        except ValueError:
            kind = _KIND_WORDS.get(convert, getattr(convert, "__name__", "a valid value"))
            raise ConfigError(f"{what} option {key} must be {kind}, got {value!r}") from None
    return path, options
