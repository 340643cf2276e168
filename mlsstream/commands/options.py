"""Command-line flags of the timed smoother, shared by ``smooth`` and ``run``.

Every field of :class:`mlsstream.config.SmootherConfig` gets one flag of the
same name (``time_scale`` -> ``--time-scale``); unset flags leave the
config's default, and ``--config FILE`` reads a ``[smoother]`` TOML table
first (precedence: defaults, file, flags).

It also holds the argparse ``type=`` checks the commands share
(:func:`positive_int`, :func:`positive_seconds`, :func:`non_negative_seconds`):
each raises :class:`argparse.ArgumentTypeError` with the rule, which argparse
prints after the flag's name (a plain ``ValueError`` would print only
"invalid <function name> value").
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tomllib
from typing import Any

from mlsstream.config import SmootherConfig
from mlsstream.errors import ConfigError

#: Help for each SmootherConfig field.
SMOOTHER_HELP: dict[str, str] = {
    "mode": "{modes} (default {default})",
    "lag": "fixed lag in seconds (the output delay in fixed-lag mode)",
    "bandwidth": "spatial Gaussian standard deviation in metres (default: automatic)",
    "time_scale": "temporal Gaussian standard deviation in seconds (default: automatic per sample)",
    "smoothness": "unit-free knob of the automatic time scale: >1 smooths more, <1 less (default 1)",
    "min_time_scale": "smallest automatic time scale, seconds",
    "max_time_scale": (
        "largest automatic time scale, seconds (default: 0.25, or 15 sample intervals "
        "below 60 Hz)"
    ),
    "degree": (
        "polynomial degree of the cross-track fit, 0-4 (default 4 offline, else 2; "
        "geometric smoothing: any degree >= 0, default 2)"
    ),
    "time_degree": (
        "polynomial degree of the along-track fit against time "
        "(default 4 offline, 3 fixed-lag, 2 causal)"
    ),
    "max_gap": (
        "a gap longer than this (seconds) starts a new segment (default: 0.25, or 4 "
        "sample intervals below 16 Hz)"
    ),
    "capacity": "ring buffer size in samples per tracker",
    "noise": "measurement noise per axis in metres (default: estimated)",
}


def _field_types() -> dict[str, type]:
    out: dict[str, type] = {}
    for f in dataclasses.fields(SmootherConfig):
        kind = str(f.type)
        out[f.name] = str if f.name == "mode" else int if kind.startswith("int") else float
    return out


SMOOTHER_FLAGS = _field_types()


#: ``--degree`` of the streaming commands (``run``): no offline or geometric default there.
STREAMING_DEGREE_HELP = "polynomial degree of the cross-track fit, 0-4 (default 2)"


def add_smoother_arguments(
    parser: argparse.ArgumentParser,
    *,
    modes: tuple[str, ...],
    default_mode: str = SmootherConfig.mode,
    skip: tuple[str, ...] = (),
) -> None:
    """Add one flag per SmootherConfig field (and ``--config``) to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    modes : tuple of str
        The ``--mode`` choices of this command (its help lists exactly these).
    default_mode : str
        The mode the command uses when ``--mode`` is not given (named in the help).
    skip : tuple of str
        SmootherConfig fields the command defines itself, or not at all.
    """
    group = parser.add_argument_group("smoother (seconds, metres; unset = default or automatic)")
    for name, kind in SMOOTHER_FLAGS.items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        if name == "mode":
            listed = f"{', '.join(modes[:-1])} or {modes[-1]}" if len(modes) > 1 else modes[0]
            text = SMOOTHER_HELP[name].format(modes=listed, default=default_mode)
            group.add_argument(flag, choices=modes, default=None, help=text)
        else:
            group.add_argument(
                flag,
                type=kind,
                default=None,
                metavar=kind.__name__.upper(),
                help=STREAMING_DEGREE_HELP
                if name == "degree" and "offline" not in modes
                else SMOOTHER_HELP.get(name, f"SmootherConfig.{name}"),
            )
    group.add_argument("--config", metavar="FILE", help="TOML file with a [smoother] table")


def named(args: argparse.Namespace, name: str) -> str:
    """How the user gave smoother setting ``name``: its flag (``--time-scale``), or, when
    the flag was not given, the key of the ``--config`` file (``time_scale in --config
    F``), so that an error names what the user wrote."""
    if getattr(args, name, None) is None and getattr(args, "config", None) is not None:
        return f"{name} in --config {args.config}"
    return "--" + name.replace("_", "-")


def smoother_params(args: argparse.Namespace, *, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Smoother keywords: the ``[smoother]`` table of ``--config``, then the flags."""
    params: dict[str, Any] = {}
    if getattr(args, "config", None) is not None:
        try:
            with open(args.config, "rb") as handle:
                document = tomllib.load(handle)
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"--config {args.config}: {err}") from None
        except UnicodeDecodeError as err:  # TOML is UTF-8; tomllib lets the codec's error out
            raise ConfigError(
                f"--config {args.config}: not a TOML file (TOML is UTF-8 text): {err.reason} "
                f"at byte {err.start}"
            ) from None
        # the file holds the [smoother] table only: settings beside it (a misspelt table
        # name, keys above the table's header) were ignored without a word
        others = sorted(set(document) - {"smoother"})
        if others:
            raise ConfigError(
                f"--config {args.config}: unknown key(s) or table(s) {', '.join(others)}; "
                "the smoother settings go in a [smoother] table"
            )
        table = document.get("smoother", {})
        if not isinstance(table, dict):
            raise ConfigError(f"--config {args.config}: [smoother] must be a table")
        unknown = sorted(set(table) - set(SMOOTHER_FLAGS))
        if unknown:
            raise ConfigError(
                f"--config {args.config}: unknown [smoother] key(s) "
                f"{', '.join(unknown)}; known: {', '.join(SMOOTHER_FLAGS)}"
            )
        params.update(table)
    for name in SMOOTHER_FLAGS:
        if name in skip:
            continue
        value = getattr(args, name, None)
        if value is not None:
            params[name] = value
    return params


def smoother_text(config: SmootherConfig) -> str:
    """The effective smoother configuration in one line (seconds, metres), for ``-v``.

    Values the mode decides are shown as they apply (no lag outside fixed-lag
    mode, the mode's default degrees); values chosen while running are ``auto``.

    Examples
    --------
    >>> smoother_text(SmootherConfig(mode="causal"))  # doctest: +NORMALIZE_WHITESPACE
    'mode=causal lag=0 bandwidth=auto time_scale=auto smoothness=1 min_time_scale=0.004
     max_time_scale=auto degree=2 time_degree=2 max_gap=auto capacity=256 noise=auto'
    """
    values: dict[str, Any] = dataclasses.asdict(config)
    values["lag"] = config.effective_lag
    values["degree"] = config.fit_degree
    values["time_degree"] = config.fit_time_degree
    parts = []
    for name, value in values.items():
        if value is None:
            value = "auto"
        elif isinstance(value, float):
            value = f"{value:g}"
        parts.append(f"{name}={value}")
    return " ".join(parts)


def positive_int(text: str) -> int:
    """argparse type: a whole number, at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number, at least 1, got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """argparse type: a positive, finite number of seconds."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def non_negative_seconds(text: str) -> float:
    """argparse type: a finite number of seconds, 0 or more."""
    value = _number(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(
            f"must be a non-negative number of seconds, got {text!r}"
        )
    return value


def ratio_below_one(text: str) -> float:
    """argparse type: a number strictly between 0 and 1."""
    value = _number(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan
