"""``mlsstream sources``: list source and sink kinds and whether their optional dependency is installed."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from dataclasses import dataclass

from mlsstream.sinks import sink_registry
from mlsstream.sources import source_registry


@dataclass(frozen=True)
class Kind:
    """One source or sink scheme as the user sees it."""

    scheme: str
    role: str
    example: str
    extra: str
    imports: tuple[str, ...]
    note: str = ""


#: What each built-in scheme needs.  ``imports`` are the import names the extra provides.
KINDS: tuple[Kind, ...] = (
    Kind(
        "serial",
        "source",
        "serial:/dev/ttyUSB0?protocol=polhemus&baudrate=115200",
        "serial",
        ("serial",),
        "protocols csv, nmea (extra nmea), polhemus, ...",
    ),
    Kind("can", "source", "can:virtual/0?dbc=tracker.dbc&map=map.toml", "can", ("can", "cantools")),
    Kind(
        "replay",
        "source",
        "replay:recordings/demo_helix.csv?speed=1",
        "",
        (),
        ".c3d needs the extra c3d; .mlscap serial, CAN logs can",
    ),
    Kind("stdout", "sink", "stdout:?format=csv|jsonl", "", ()),
    Kind("csv", "sink", "csv:out.csv", "", ()),
    Kind("udp", "sink", "udp://127.0.0.1:9870", "", ()),
    Kind("osc", "sink", "osc://127.0.0.1:9000?axes=x,z,y", "osc", ("pythonosc",)),
    Kind("lsl", "sink", "lsl:mlsstream?rate=120", "lsl", ("pylsl",)),
)


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def availability(kind: Kind, target: str) -> str:
    """``ok``, ``missing extra NAME`` or ``not in this build`` for one scheme.

    ``target`` is the registry's ``"module:factory"`` string.
    """
    module = target.partition(":")[0]
    if not _has(module):
        return "not in this build"
    missing = [name for name in kind.imports if not _has(name)]
    if missing:
        return f"missing: pip install 'mlsstream[{kind.extra}]'"
    return "ok"


def rows() -> list[tuple[str, str, str, str, str]]:
    """(scheme, role, status, extra, example) for every known source and sink scheme."""
    registries = {"source": source_registry(), "sink": sink_registry()}
    out = []
    known = set()
    for kind in KINDS:
        target = registries[kind.role].get(kind.scheme)
        if target is None:
            continue
        known.add((kind.role, kind.scheme))
        example = kind.example + (f"  ({kind.note})" if kind.note else "")
        out.append((kind.scheme, kind.role, availability(kind, target), kind.extra or "-", example))
    for role, registry in registries.items():
        for scheme, target in sorted(registry.items()):
            if (role, scheme) not in known:
                plugin = Kind(scheme, role, f"{scheme}:...", "", ())
                out.append((scheme, role, availability(plugin, target), "-", f"plugin {target}"))
    return out


def main(args: argparse.Namespace) -> int:
    """Print the table."""
    table = rows()
    widths = [max(len(r[i]) for r in table) for i in range(4)]
    header = ("scheme", "role", "status", "extra")
    widths = [max(w, len(h)) for w, h in zip(widths, header, strict=True)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + "  example"
    print(line)
    for r in table:
        print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths, strict=True)) + "  " + r[4])
    sys.stdout.flush()
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sources`` command."""
    parser = subparsers.add_parser(
        "sources",
        help="list source and sink kinds and whether their optional dependency is installed",
        description="List source and sink URL schemes, whether each is usable here, the "
        "extra that provides it, and an example URL.",
    )
    parser.set_defaults(func=main)
