"""Tables and the Markdown report of a benchmark run (every figure from the run).

Display units: millimetres, milliseconds, microseconds.  A value that does
not apply (no still segment, no gap, ...) is shown as an em dash, never as
``nan``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy

from mlsstream.bench.bounds import SUPPORT
from mlsstream.bench.cases import SPIKE_PROBE_AMPLITUDE
from mlsstream.bench.runner import BenchResult, Row

DASH = "—"
#: Protocol (c) verdict when a side did not reach the target jitter: no comparison.
UNMATCHED = "not matched"
#: Issue 5 thresholds, applied to the figures of the run.
FIXED_LAG_MARGIN = 1.15
LEAK_LIMIT = 0.0005
GAP_SIGMA_LIMIT = 2.0

MM = 1e3
MS = 1e3
US = 1e6


def fmt(value: Any, digits: int = 2, scale: float = 1.0) -> str:
    """A number scaled and rounded, or an em dash when missing or not finite."""
    if value is None:
        return DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float | np.floating | np.integer):
        v = float(value) * scale
        if not math.isfinite(v):
            return DASH
        return f"{v:.{digits}f}"
    return str(value)


def _value(v: Any) -> str:
    if v is None:
        return "auto"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float | np.floating):
        return f"{float(v):.3g}" if math.isfinite(float(v)) else DASH
    if isinstance(v, dict):
        if len(v) == 1:
            return _value(next(iter(v.values())))
        return "{" + ", ".join(f"{k}: {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def fmt_params(params: dict[str, Any]) -> str:
    """Parameters as ``k=v`` pairs with 3 significant digits (``None`` shown as ``auto``)."""
    parts = []
    for k, v in params.items():
        if k == "sigma" and isinstance(v, float):
            parts.append(f"R=({v * MM:.3g} mm)^2")
        else:
            parts.append(f"{k}={_value(v)}")
    return " ".join(parts) if parts else "(defaults)"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def plain_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A fixed-width text table for the console."""
    cols = list(zip(header, *rows, strict=True)) if rows else [(h,) for h in header]
    widths = [max(len(c) for c in col) for col in cols]
    out = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    out.append("  ".join("-" * w for w in widths))
    out += [
        "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    ]
    return "\n".join(out)


# ----------------------------------------------------------------- machine


def machine_info() -> dict[str, str]:
    """CPU model, cores, platform and library versions of this machine."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = "unknown"
    try:
        here = Path(__file__).resolve().parent
        commit = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=10,
                check=False,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "commit": commit,
    }


# ----------------------------------------------------------------- selections


def _rows(result: BenchResult, protocol: str, case: str) -> dict[str, Row]:
    return {r.method: r for r in result.select(protocol=protocol, case=case)}


def _peer(name: str) -> bool:
    return not name.startswith("mls-") and name != "raw input"


def _mode(result: BenchResult, name: str) -> str:
    return next((m.mode for m in result.methods if m.name == name), "-")


def best_peer(
    result: BenchResult, case: str, *, modes: Sequence[str], protocols: Sequence[str] = ("a", "b")
) -> Row | None:
    """The peer row with the lowest moving RMSE on a case among modes and protocols."""
    cands = [
        r
        for r in result.rows
        if r.case == case
        and _peer(r.method)
        and r.mode in modes
        and r.protocol in protocols
        and math.isfinite(r.rmse)
    ]
    return min(cands, key=lambda r: r.rmse) if cands else None


FLOOR_HEADER = ("linear floor mm", "mlsstream / floor", "floor / peer")
FLOOR_NOTE = (
    "Linear floor (mlsstream.bench.bounds): the RMSE of the time-invariant linear filter "
    f"over {SUPPORT:g} s of past input and the mode's look-ahead (fixed lag: 50 ms; offline: "
    f"{SUPPORT:g} s) whose taps are fitted to the truth by least squares on the case's own "
    "moving samples. No Savitzky-Golay, moving-average, Butterworth or steady-state Kalman "
    "filter of that reach can score below it there; an adaptive smoother can. 'mlsstream / "
    "floor' is the mlsstream entry's RMSE on the floor's samples over the floor. A star: "
    "some moving samples have no whole window of input (near dropouts, or motion at the "
    "record's ends) and are left out of both; 'floor / peer' is then not given, the peer's "
    "RMSE being over all of them."
)


def _floor(result: BenchResult, case: str, mode: str) -> dict[str, float]:
    """The case's linear floor in ``mode`` (:func:`mlsstream.bench.runner.floors`):
    ``rmse``, ``share`` and ``mls``, nan where missing."""
    got = result.residuals.get(case, {}).get("linear_floor", {}).get(mode, {})
    return {k: float(got.get(k, math.nan)) for k in ("rmse", "share", "mls")}


def _floor_cells(floor: dict[str, float], peer: Row | None) -> list[str]:
    """Table cells: the floor, mlsstream's RMSE over the floor's own, and (only when the
    floor covers every sample of the bench's RMSE) the floor over the peer's RMSE."""
    whole = floor["share"] == 1.0
    return [
        fmt(floor["rmse"], 3, MM) + ("" if whole or not math.isfinite(floor["rmse"]) else "*"),
        fmt(floor["mls"] / floor["rmse"], 3),
        fmt(floor["rmse"] / peer.rmse if whole and peer else None, 3),
    ]


def has_mls(result: BenchResult) -> bool:
    """True when the run included mlsstream entries."""
    return any(m.family == "mlsstream" for m in result.methods)


# ----------------------------------------------------------------- console


def rmse_matrix(result: BenchResult, protocol: str) -> tuple[list[str], list[list[str]]]:
    """Rows = methods, columns = cases (C1..), moving RMSE in mm."""
    names = ["raw input"] + [m.name for m in result.methods]
    header = ["method", *[f"C{i + 1}" for i in range(len(result.cases))]]
    rows = []
    for name in names:
        cells = []
        for case in result.cases:
            r = _rows(result, protocol if name != "raw input" else "a", case.name).get(name)
            cells.append(fmt(r.rmse if r else None, 2, MM))
        if any(c != DASH for c in cells):
            rows.append([name, *cells])
    return header, rows


def protocol_c_rows(result: BenchResult) -> list[list[str]]:
    out = []
    for case in result.cases:
        for r in result.select(protocol="c", case=case.name):
            out.append(
                [
                    case.name,
                    r.method,
                    fmt(r.jitter_first_ratio, 3),
                    "yes" if r.matched else "NO",
                    fmt(r.lag, 1, MS),
                    fmt(r.lag_min, 1, MS),
                    fmt(r.rmse, 2, MM),
                    fmt(r.accel, 3, MM),
                    fmt_params(r.params),
                ]
            )
    return out


C_HEADER = [
    "case",
    "method",
    "J/Jin (still)",
    "matched",
    "lag ms",
    "least lag ms",
    "RMSE mm",
    "accel mm/fr^2",
    "parameters",
]


def format_console(result: BenchResult) -> str:
    """The table printed by ``mlsstream bench``."""
    parts = ["Cases:"]
    parts += [f"  C{i + 1} {c.name}" for i, c in enumerate(result.cases)]
    for protocol, title in (
        ("a", "moving RMSE (mm), protocol (a) default/automatic parameters"),
        ("b", "moving RMSE (mm), protocol (b) oracle-tuned"),
    ):
        header, rows = rmse_matrix(result, protocol)
        parts += ["", title, plain_table(header, rows)]
    parts += [
        "",
        (
            f"protocol (c) matched jitter J/Jin = {result.settings['jitter_ratio']:g} "
            "on the first still segment, least RMSE among matched"
        ),
        plain_table(C_HEADER[:-1], [r[:-1] for r in protocol_c_rows(result)]),
    ]
    tgt = targets(result)
    if tgt["lines"]:
        parts += ["", "issue 5 targets:"] + [f"  {line}" for line in tgt["lines"]]
    parts += ["", f"elapsed {result.elapsed:.1f} s"]
    if result.errors:
        parts += ["errors:"] + [f"  {e}" for e in result.errors]
    return "\n".join(parts)


# ----------------------------------------------------------------- targets


def targets(result: BenchResult) -> dict[str, Any]:
    """Issue 5 comparisons computed from the rows: tables, one-line verdicts, shortfalls."""
    out: dict[str, Any] = {"tables": [], "lines": [], "behind": []}
    synthetic = [c for c in result.cases if c.kind == "synthetic"]
    mls = has_mls(result)
    if not mls:
        out["lines"].append(
            "mlsstream.offline.smooth_timed is not available in this build: "
            "no mlsstream entries, targets not evaluated"
        )

    # 1. offline (a) vs best oracle-tuned peer of any mode
    rows = []
    for c in result.cases:
        peer = best_peer(result, c.name, modes=("causal", "fixed-lag", "offline"))
        mine = _rows(result, "a", c.name).get("mls-offline")
        ratio = mine.rmse / peer.rmse if mine and peer else math.nan
        met = ratio <= 1.0 and ((ratio < 1.0) if c.tags & {"corner", "spike"} else True)
        rows.append(
            [
                c.name,
                c.kind,
                fmt(mine.rmse if mine else None, 3, MM),
                f"{peer.method} ({peer.protocol})" if peer else DASH,
                fmt(peer.rmse if peer else None, 3, MM),
                fmt(ratio, 3),
                ("yes" if met else "NO") if mine else DASH,
                *_floor_cells(_floor(result, c.name, "offline"), peer),
            ]
        )
        if mine and peer and not met and c.kind == "synthetic":
            out["behind"].append(
                f"offline (a) on {c.name}: mls-offline {mine.rmse * MM:.3f} mm "
                f"vs {peer.method} ({peer.protocol}) {peer.rmse * MM:.3f} mm "
                f"(x{ratio:.2f})"
            )
    out["tables"].append(
        (
            (
                "Offline at automatic parameters vs the best peer of any mode, oracle-tuned or at "
                "its defaults, whichever is better; target: ratio <= 1 on every synthetic case, < 1 "
                "on corner and spike cases"
            ),
            [
                "case",
                "kind",
                "mls-offline (a) RMSE mm",
                "best peer (protocol)",
                "peer RMSE mm",
                "ratio",
                "met",
                *FLOOR_HEADER,
            ],
            rows,
            FLOOR_NOTE,
        )
    )
    if mls:
        done = [r for r in rows if r[0] in {c.name for c in synthetic} and r[6] != DASH]
        n_met = sum(r[6] == "yes" for r in done)
        out["lines"].append(
            f"offline (a) vs best oracle peer: met on {n_met}/{len(done)} synthetic cases"
        )

    # 2. fixed lag 50 ms (a) vs best offline peer (a or b)
    rows = []
    for c in result.cases:
        peer = best_peer(result, c.name, modes=("offline",))
        mine = _rows(result, "a", c.name).get("mls-fixed-lag-50ms")
        ratio = mine.rmse / peer.rmse if mine and peer else math.nan
        met = ratio <= FIXED_LAG_MARGIN
        rows.append(
            [
                c.name,
                fmt(mine.rmse if mine else None, 3, MM),
                peer.method + f" ({peer.protocol})" if peer else DASH,
                fmt(peer.rmse if peer else None, 3, MM),
                fmt(ratio, 3),
                ("yes" if met else "NO") if mine else DASH,
                *_floor_cells(_floor(result, c.name, "fixed-lag"), peer),
            ]
        )
        if mine and peer and not met:
            floor = _floor(result, c.name, "fixed-lag")
            reach = ""
            if floor["share"] == 1.0:  # what any fixed linear filter with this lag could do
                verdict = "within" if floor["rmse"] <= FIXED_LAG_MARGIN * peer.rmse else "beyond"
                reach = (
                    f"; the linear floor at 50 ms is {floor['rmse'] * MM:.3f} mm, the target "
                    f"is {verdict} a fixed linear filter's reach"
                )
            out["behind"].append(
                f"fixed-lag 50 ms (a) on {c.name}: {mine.rmse * MM:.3f} mm vs "
                f"best offline {peer.method} {peer.rmse * MM:.3f} mm "
                f"(x{ratio:.2f}, target x{FIXED_LAG_MARGIN}){reach}"
            )
    out["tables"].append(
        (
            (
                f"Fixed lag 50 ms at automatic parameters vs the best offline peer (a or b); target: "
                f"ratio <= {FIXED_LAG_MARGIN}"
            ),
            [
                "case",
                "mls-fixed-lag-50ms (a) RMSE mm",
                "best offline peer",
                "peer RMSE mm",
                "ratio",
                "met",
                *FLOOR_HEADER,
            ],
            rows,
            FLOOR_NOTE,
        )
    )
    if mls:
        n_met = sum(r[5] == "yes" for r in rows)
        floors = [float(r[-1]) for r in rows if r[-1] != DASH]  # the whole floors only
        out["lines"].append(
            f"fixed-lag 50 ms vs best offline peer: within "
            f"{FIXED_LAG_MARGIN:g}x on {n_met}/{len(rows)} cases; the linear floor at 50 ms "
            f"is within it on {sum(f <= FIXED_LAG_MARGIN for f in floors)}/{len(floors)} "
            "cases with a floor on every moving sample"
        )

    # 3. causal at matched jitter
    rows = []
    for c in result.cases:
        cr = _rows(result, "c", c.name)
        if not cr:
            continue
        mine = cr.get("mls-causal")
        for peer_name in ("one-euro", "kalman-cv", "sg-causal"):
            p = cr.get(peer_name)
            if p is None:
                continue
            ok_lag = mine is not None and abs(mine.lag) < abs(p.lag)
            ok_rmse = mine is not None and mine.rmse < p.rmse
            # a comparison at matched jitter only when both reached the target
            matched = mine is not None and bool(mine.matched) and bool(p.matched)
            verdict = ("yes" if ok_lag and ok_rmse else "NO") if matched else UNMATCHED
            rows.append(
                [
                    c.name,
                    peer_name,
                    fmt(p.lag, 2, MS),
                    fmt(p.lag_min, 2, MS),
                    fmt(p.rmse, 3, MM),
                    fmt(mine.lag if mine else None, 2, MS),
                    fmt(mine.rmse if mine else None, 3, MM),
                    verdict if mine else DASH,
                ]
            )
            if mine and not matched:
                who = " and ".join(
                    name for name, r in (("mls-causal", mine), (peer_name, p)) if not r.matched
                )
                out["behind"].append(
                    f"causal (c) on {c.name} vs {peer_name}: not compared, {who} did not reach "
                    f"the target jitter (J/Jin {fmt(mine.jitter_first_ratio, 3)} vs "
                    f"{fmt(p.jitter_first_ratio, 3)}, target "
                    f"{result.settings.get('jitter_ratio', math.nan):g})"
                )
            elif mine and not (ok_lag and ok_rmse):
                out["behind"].append(
                    f"causal (c) on {c.name} vs {peer_name}: lag {mine.lag * MS:.2f} vs "
                    f"{p.lag * MS:.2f} ms, RMSE {mine.rmse * MM:.3f} vs {p.rmse * MM:.3f} mm"
                )
    out["tables"].append(
        (
            (
                "Causal at matched still jitter (protocol c): lower |lag| and lower moving RMSE than "
                f"each tuned peer ('{UNMATCHED}': one of the two did not reach the target jitter, "
                "so there is no comparison)"
            ),
            [
                "case",
                "peer",
                "peer lag ms",
                "peer least lag ms",
                "peer RMSE mm",
                "mls-causal lag ms",
                "mls-causal RMSE mm",
                "both lower",
            ],
            rows,
        )
    )
    if mls and rows:
        n_met = sum(r[-1] == "yes" for r in rows)
        compared = [r for r in rows if r[-1] in ("yes", "NO")]
        unmatched = len(rows) - len(compared)
        out["lines"].append(
            f"causal at matched jitter: better in lag and RMSE in {n_met}/{len(compared)} "
            "comparisons"
            + (f"; {unmatched} not compared (target jitter not reached)" if unmatched else "")
        )

    # 4. single spike leakage
    rows = []
    probe = result.settings.get("spike_probe_case")
    amp = SPIKE_PROBE_AMPLITUDE
    noise = next((f"{c.sigma * MM:g}" for c in result.cases if c.name == probe), DASH)
    for r in result.rows:
        if r.case == probe and r.protocol in ("a", "b") and math.isfinite(r.leak):
            rows.append(
                [
                    r.method,
                    r.protocol,
                    fmt(r.leak, 2, MM),
                    fmt(r.leak_neighbours, 3, MM),
                    fmt(r.leak_neighbours / amp, 4),
                    fmt(r.leak_beyond_loss, 3, MM),
                ]
            )
            if (
                r.method.startswith("mls-")
                and r.protocol == "a"
                and r.leak_neighbours >= LEAK_LIMIT
            ):
                out["behind"].append(
                    f"spike leakage of {r.method} (a): "
                    f"{r.leak_neighbours * MM:.3f} mm at the neighbours "
                    f"(target < {LEAK_LIMIT * MM:g} mm), of which "
                    f"{r.leak_beyond_loss * MM:.3f} mm beyond the loss of the sample"
                )
    out["tables"].append(
        (
            (
                f"One {amp * 100:g} cm spike on {probe} ({noise} mm noise): output "
                "shift; target for mlsstream: "
                f"< {LEAK_LIMIT * MM:g} mm at the neighbours"
            ),
            [
                "method",
                "protocol",
                "max shift mm (incl. spiked sample)",
                "max shift at neighbours mm",
                "neighbours / amplitude",
                "shift at neighbours beyond losing the sample mm",
            ],
            rows,
            (
                "The last column compares the spiked run with a run in which the spiked "
                "sample is missing instead. A filter that rejects the spike completely "
                "scores 0 there; the shift it still has at the neighbours is the loss of "
                "one sample's measurement (its noise), the weight the filter gives a "
                "neighbour times that noise, which no spike test can remove."
            ),
        )
    )

    # 5. corner error
    rows = []
    for c in result.cases:
        if "corner" not in c.tags:
            continue
        crs = [
            r
            for r in result.rows
            if r.case == c.name
            and math.isfinite(r.corner)
            and r.method != "raw input"
            and r.protocol in ("a", "b")
        ]
        peers_best = min((r.corner for r in crs if _peer(r.method)), default=math.nan)
        for r in sorted(crs, key=lambda r: r.corner):
            rows.append(
                [
                    c.name,
                    r.method,
                    r.protocol,
                    fmt(r.corner, 2, MM),
                    fmt(
                        math.degrees(r.corner_angle) if math.isfinite(r.corner_angle) else math.nan,
                        2,
                    ),
                ]
            )
            if r.method.startswith("mls-") and r.protocol == "a" and not r.corner < peers_best:
                out["behind"].append(
                    f"corner error on {c.name}: {r.method} (a) "
                    f"{r.corner * MM:.2f} mm vs best peer "
                    f"{peers_best * MM:.2f} mm"
                )
    out["tables"].append(
        (
            (
                "Corner position error (max within +-50 ms of each corner) and turn-angle error; "
                "target: mlsstream below every peer"
            ),
            ["case", "method", "protocol", "corner error mm", "angle error deg"],
            rows,
        )
    )

    _corner_seeds(result, out, mls)

    # 6. gaps
    rows = []
    for c in result.cases:
        if "gap" not in c.tags:
            continue
        for r in result.rows:
            if r.case == c.name and r.protocol in ("a", "b") and math.isfinite(r.gap_rmse):
                ratio = r.gap_rmse / c.sigma
                rows.append(
                    [
                        c.name,
                        r.method,
                        r.protocol,
                        fmt(r.gap_bridged, 1, 100),
                        fmt(r.gap_rmse, 2, MM),
                        fmt(ratio, 2),
                        fmt(r.recovery, 1, MS),
                    ]
                )
                if (
                    r.method.startswith("mls-")
                    and r.protocol == "a"
                    and not (ratio <= GAP_SIGMA_LIMIT)
                    and c.kind == "synthetic"
                ):
                    out["behind"].append(
                        f"gap bridging on {c.name}: {r.method} (a) gap RMSE "
                        f"{r.gap_rmse * MM:.2f} mm = {ratio:.2f} sigma "
                        f"(target <= {GAP_SIGMA_LIMIT:g})"
                    )
            elif (
                r.case == c.name
                and r.protocol == "a"
                and r.method.startswith("mls-")
                and r.gap_bridged == 0.0
            ):
                rows.append(
                    [c.name, r.method, r.protocol, fmt(0.0, 1), DASH, DASH, fmt(r.recovery, 1, MS)]
                )
                out["behind"].append(
                    f"gap bridging on {c.name}: {r.method} (a) leaves the "
                    "dropouts without output, so nothing is bridged"
                )
        refs = result.residuals.get(c.name, {}).get("extrapolated_truth", {})
        for name, value in refs.items():
            rows.append(
                [c.name, f"truth at {name}", "ref", "100.0", fmt(value, 2, MM),
                 fmt(value / c.sigma, 2), DASH]
            )  # fmt: skip
    out["tables"].append(
        (
            (
                f"Error over dropouts: gap RMSE, as a multiple of the noise sigma (target <= "
                f"{GAP_SIGMA_LIMIT:g} for mlsstream on the 100 ms dropouts), recovery to < 2 sigma"
            ),
            [
                "case",
                "method",
                "protocol",
                "gap rows with output %",
                "gap RMSE mm",
                "gap RMSE / sigma",
                "recovery ms",
            ],
            rows,
            (
                "Protocol 'ref' (synthetic cases): the noise-free truth itself, extrapolated "
                "over each dropout from its last sample before it at constant velocity or "
                "constant acceleration (mlsstream.bench.bounds.extrapolated_truth): what a "
                "causal bridge of that order reaches with a perfect estimate of the motion."
            ),
        )
    )

    # 7. order violations
    rows = []
    for m in result.methods:
        vals = [
            r.order
            for r in result.rows
            if r.method == m.name and r.protocol == "a" and math.isfinite(r.order)
        ]
        if vals:
            rows.append([m.name, fmt(100 * float(np.mean(vals)), 3), fmt(100 * max(vals), 3)])
    raw = [r.order for r in result.rows if r.method == "raw input" and math.isfinite(r.order)]
    if raw:
        rows.insert(0, ["raw input", fmt(100 * float(np.mean(raw)), 3), fmt(100 * max(raw), 3)])
    out["tables"].append(
        (
            (
                "Order violations (protocol a): % of forward pairs whose output steps back along the "
                "true curve by more than 0.1 sigma"
            ),
            ["method", "mean over cases %", "worst case %"],
            rows,
        )
    )

    # 8. cost per sample
    rows = []
    ref = result.cases[0].name if result.cases else ""
    for r in result.select(protocol="a", case=ref):
        if math.isfinite(r.seconds_per_sample):
            rows.append([r.method, r.mode, fmt(r.seconds_per_sample, 2, US)])
    out["tables"].append(
        (
            (
                f"Cost per 3-D sample at default parameters on {ref} (whole-record wall time / samples; "
                "not the streaming speed benchmark of issue 9)"
            ),
            ["method", "mode", "us per sample"],
            rows,
        )
    )
    return out


# ----------------------------------------------------------------- report


FULL_HEADER = [
    "method",
    "mode",
    "prot",
    "parameters",
    "RMSE mm",
    "J mm",
    "J/Jin",
    "lag ms",
    "accel mm/fr^2",
    "tan mm",
    "norm mm",
    "order %",
    "gap RMSE mm",
    "recov ms",
    "corner mm",
    "spike-zone RMSE mm",
    "no output %",
    "us/sample",
]


def _corner_seeds(result: BenchResult, out: dict[str, Any], mls: bool) -> None:
    """5b. The corner error of every method at (a) over the corner cases' seeds."""
    for c in result.cases:
        # in the order they ran (seed order; sorted names would put "seed 10" before "seed 2")
        repeats = list(
            dict.fromkeys(r.case for r in result.corner_rows if r.case.startswith(f"{c.name} seed "))
        )
        if "corner" not in c.tags or not repeats:
            continue
        names = [c.name, *repeats]
        by: dict[str, dict[str, float]] = {}
        for r in [*result.rows, *result.corner_rows]:
            if r.case in names and r.protocol == "a" and r.method != "raw input":
                by.setdefault(r.method, {})[r.case] = r.corner
        # methods with a corner error at every seed: (method, per-seed errors)
        complete = [
            (m, [v.get(n, math.nan) for n in names])
            for m, v in by.items()
            if all(math.isfinite(v.get(n, math.nan)) for n in names)
        ]
        peers = [e for m, e in complete if _peer(m)]
        best = np.min(peers, axis=0) if peers else np.full(len(names), np.nan)
        best_mean = min((float(np.mean(e)) for e in peers), default=math.nan)
        rows = []
        for m, e in sorted(complete, key=lambda me: float(np.mean(me[1]))):
            below = int(np.sum(np.asarray(e) < best))
            mean = float(np.mean(e))
            share = f"{below}/{len(names)}" if m.startswith("mls-") else DASH
            rows.append(
                [m, *(fmt(x, 2, MM) for x in e), fmt(mean, 2, MM), fmt(max(e), 2, MM), share]
            )
            if mls and m in ("mls-offline", "mls-fixed-lag-50ms"):
                out["lines"].append(
                    f"corner error over {len(names)} seeds (a): {m} below every peer's on "
                    f"{below}/{len(names)}, mean {mean * MM:.2f} mm vs the best peer's "
                    f"{best_mean * MM:.2f} mm"
                )
                if not mean < best_mean:
                    out["behind"].append(
                        f"corner error on {c.name} over {len(names)} seeds: {m} (a) mean "
                        f"{mean * MM:.2f} mm vs the best peer's mean {best_mean * MM:.2f} mm"
                    )
        seeds = ["seed 0"] + [n[len(c.name) + 1 :] for n in repeats]
        out["tables"].append(
            (
                (
                    f"Corner position error on {c.name} at protocol (a) over several seeds (seed 0 "
                    "is the case above; the others are the same recipe with other noise and "
                    "corners, no oracle search), mm"
                ),
                ["method", *seeds, "mean", "worst", "below every peer"],
                rows,
            )
        )


def _full_row(r: Row) -> list[str]:
    return [
        r.method,
        r.mode,
        r.protocol,
        fmt_params(r.params),
        fmt(r.rmse, 3, MM),
        fmt(r.jitter, 3, MM),
        fmt(r.jitter_ratio, 3),
        fmt(r.lag, 2, MS),
        fmt(r.accel, 4, MM),
        fmt(r.tangential, 3, MM),
        fmt(r.normal, 3, MM),
        fmt(r.order, 3, 100),
        fmt(r.gap_rmse, 3, MM),
        fmt(r.recovery, 1, MS),
        fmt(r.corner, 2, MM),
        fmt(r.spike_rmse, 3, MM),
        fmt(r.nan_fraction, 2, 100),
        fmt(r.seconds_per_sample, 2, US),
    ]


def render(
    result: BenchResult,
    *,
    command: str,
    plots: Sequence[str] = (),
    date: str | None = None,
    machine: dict[str, str] | None = None,
) -> str:
    """The Markdown report."""
    machine = machine_info() if machine is None else machine
    date = date or _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    s = result.settings
    lines = [
        "# mlsstream benchmark report",
        "",
        "## Run",
        "",
        f"- Command: `{command}`",
        f"- Date: {date}",
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, {machine['platform']}",
        (
            f"- Software: Python {machine['python']}, NumPy {machine['numpy']}, SciPy "
            f"{machine['scipy']}, mlsstream commit {machine['commit']}"
        ),
        (
            f"- Elapsed: {result.elapsed:.1f} s; quick: {'yes' if s['quick'] else 'no'}; worker "
            f"processes: {s.get('jobs', 1)} (costs per sample are measured with them side by side)"
        ),
        (
            f"- Protocol (c) target: J/Jin = {s['jitter_ratio']:g} on the first still segment, "
            f"tolerance +-{s['jitter_tolerance'] * 100:g} %; fixed lag 50 ms; spike probe on "
            f"{s['spike_probe_case']}"
        ),
        f"- mlsstream entries: {'yes' if has_mls(result) else 'no (mlsstream.offline not available)'}",
        "",
        (
            "Units: mm, ms, us. RMSE is over moving samples with input present (spiked samples "
            "excluded), without lag compensation. J is the jitter on still segments, J/Jin its "
            "ratio to the raw input's. Lag is the best shift of the output against the truth on "
            "moving samples (parabola-refined; negative = ahead). Accel error in mm per frame^2 at "
            "the case's rate. tan/norm: RMS error along and across the true track. Order: % of "
            "forward pairs stepping back along the true curve. A dash means not applicable."
        ),
        "",
        "## Methods",
        "",
        table(
            ["method", "mode", "defaults, automatic choices and gap handling"],
            [[m.name, m.mode, m.note] for m in result.methods],
        ),
        "",
        "## Cases",
        "",
        table(
            [
                "id",
                "case",
                "kind",
                "description",
                "samples",
                "s",
                "rate Hz",
                "noise mm",
                "noise est. mm",
                "still s",
                "missing %",
                "corners",
                "spikes",
            ],
            [
                [
                    f"C{i + 1}",
                    c.name,
                    c.kind,
                    c.description,
                    str(c.n),
                    fmt(c.duration, 1),
                    fmt(c.rate, 0),
                    fmt(c.sigma, 2, MM),
                    fmt(result.residuals.get(c.name, {}).get("sigma_estimated"), 3, MM),
                    fmt(float(np.sum(np.diff(c.times, prepend=c.times[0])[c.still])), 2),
                    fmt(100 * float(np.mean(c.gap)), 1),
                    str(len(c.corners)),
                    str(len(c.spikes)),
                ]
                for i, c in enumerate(result.cases)
            ],
        ),
        "",
        "## Summary: moving RMSE (mm)",
        "",
    ]
    for protocol, title in (
        ("a", "Protocol (a), default or automatic parameters"),
        ("b", "Protocol (b), oracle-tuned by grid search against the truth"),
    ):
        header, rows = rmse_matrix(result, protocol)
        lines += [f"### {title}", "", table(header, rows), ""]
    lines += [
        "### Protocol (c), matched still jitter",
        "",
        (
            "Each method's knob (1 euro: mincutoff per beta; Kalman: q; SG: window per order; "
            "mlsstream: smoothness, then time_scale when smoothness cannot reach the target) "
            "is bisected to the target jitter on the first "
            "still segment; among the settings within tolerance the lowest moving RMSE is kept "
            "(its lag in 'lag ms'); 'least lag ms' is the smallest |lag| any matched setting "
            "reaches. Synthetic cases only: the recordings have no truly stationary "
            "segment."
        ),
        "",
        table(C_HEADER, protocol_c_rows(result)),
        "",
    ]
    tgt = targets(result)
    lines += ["## Targets (issue 5) and other figures", ""]
    lines += [f"- {line}" for line in tgt["lines"]] + [""]
    for title, header, rows, *note in tgt["tables"]:
        lines += [f"### {title}", "", table(header, rows) if rows else "(no rows in this run)", ""]
        lines += [*note, ""] if note else []
    lines += ["## Where mlsstream is behind a peer", ""]
    if not has_mls(result):
        lines += ["Not evaluated: no mlsstream entries in this run.", ""]
    elif tgt["behind"]:
        lines += [f"- {b}" for b in tgt["behind"]] + [""]
    else:
        lines += ["Nowhere in this run.", ""]
    lines += ["## Full results per case (protocols a and b)", ""]
    for i, c in enumerate(result.cases):
        rows = [r for r in result.rows if r.case == c.name and r.protocol in ("a", "b")]
        lines += [
            f"### C{i + 1} {c.name}",
            "",
            c.description,
            "",
            table(FULL_HEADER, [_full_row(r) for r in rows]),
            "",
        ]
    if plots:
        lines += ["## Plots", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots] + [""]
    if result.errors:
        lines += ["## Errors", ""] + [f"- {e}" for e in result.errors] + [""]
    return "\n".join(lines)


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _clean(v: Any) -> Any:
    """``v`` for JSON: non-finite floats as None, containers cleaned through."""
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _json_rows(rows: Sequence[Row]) -> list[dict[str, Any]]:
    return [_clean(dict(r.__dict__)) for r in rows]


def write_report(
    result: BenchResult, out_dir: str | os.PathLike[str], *, command: str, plots: bool = True
) -> Path:
    """Write ``report.md``, ``results.json`` and (with matplotlib) PNG plots; returns the report."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    made: list[str] = []
    if plots:
        from mlsstream.bench import plots as plotting

        made = plotting.make_plots(result, out)
    text = render(result, command=command, plots=made)
    path = out / "report.md"
    _atomic_write(path, text.encode())
    _atomic_write(
        out / "results.json",
        json.dumps(
            {
                "settings": result.settings,
                "machine": machine_info(),
                "rows": _json_rows(result.rows),
                "corner_rows": _json_rows(result.corner_rows),
                "cases": {name: _clean(info) for name, info in result.residuals.items()},
                "errors": result.errors,
            },
            indent=1,
            default=str,
        ).encode(),
    )
    return path
