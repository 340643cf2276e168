"""Command-line entry point: ``mlsstream COMMAND ...``.

Each command lives in ``mlsstream/commands/<name>.py`` and provides
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.
This module only dispatches and maps exceptions to exit codes:

* 0 success;
* 1 a failure while running (device lost, disk full), or an optional extra that
  is not installed (the line names it); one line on stderr, the traceback with ``-v``;
* 2 bad arguments or bad input (one line naming the parameter or the file and
  line, and the rule), such as the first bad record of a ``strict=1`` source;
* 130 interrupted by Ctrl-C after a clean shutdown.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Sequence

from mlsstream.errors import AdapterUnavailableError, ConfigError, FrameError, InputError

#: Command modules, in the order ``--help`` lists them.
COMMANDS = ("demo", "smooth", "run", "sources", "emulate", "record", "bench")


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


#: Commands that run the compiled kernel.
SMOOTHING_COMMANDS = ("demo", "smooth", "run", "emulate", "bench")


def _announce_first_compile() -> None:
    """One line on stderr before numba compiles the kernel (the first run only)."""
    try:
        from mlsstream.kernel import compiled_on_disk
    except ImportError:  # numba missing: the command says so itself
        return
    if not compiled_on_disk():
        print(
            "mlsstream: compiling the numeric kernel (once; 1 to 2 minutes on 2 cores, "
            "then cached on disk)",
            file=sys.stderr,
            flush=True,
        )


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every available command registered."""
    parser = _Parser(
        prog="mlsstream",
        description="Smooth 3-D tracker paths with the moving-least-squares projection.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="tracebacks and details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"mlsstream.commands.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"mlsstream.commands.{name}":
                continue  # command not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in SMOOTHING_COMMANDS:
        _announce_first_compile()
    try:
        return int(args.func(args))
    except (ConfigError, InputError, FrameError) as err:
        print(f"mlsstream {args.command}: error: {err}", file=sys.stderr)
        if args.verbose:
            traceback.print_exc()
        return 2
    except KeyboardInterrupt:
        print(f"mlsstream {args.command}: interrupted", file=sys.stderr)
        return 130
    except (OSError, RuntimeError, AdapterUnavailableError) as err:
        print(f"mlsstream {args.command}: failed: {err}", file=sys.stderr)
        if args.verbose:
            traceback.print_exc()
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
