"""PNG plots of a benchmark run (needs matplotlib, the ``plot`` extra).

Without matplotlib :func:`make_plots` returns an empty list and the report
is written without plots.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

from mlsstream.bench.runner import BenchResult


def _save(fig, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def make_plots(result: BenchResult, out: Path) -> list[str]:
    """Write the plots into ``out``; returns their file names (empty without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    made = []
    # 1. RMSE ratio to the best method per case, protocol b (a for methods without a grid)
    names = [m.name for m in result.methods]
    cases = [c.name for c in result.cases]
    grid = np.full((len(names), len(cases)), np.nan)
    for j, c in enumerate(cases):
        for i, n in enumerate(names):
            rows = [r for r in result.select(case=c, method=n) if r.protocol in ("a", "b")]
            vals = [r.rmse for r in rows if math.isfinite(r.rmse)]
            if vals:
                grid[i, j] = min(vals)
        col = grid[:, j]
        if np.isfinite(col).any():
            grid[:, j] = col / np.nanmin(col)
    fig, ax = plt.subplots(figsize=(4.0 + 0.6 * len(cases), 1.2 + 0.35 * len(names)))
    im = ax.imshow(np.log2(grid), cmap="viridis_r", aspect="auto", vmin=0, vmax=3)
    ax.set_xticks(range(len(cases)), [f"C{j + 1}" for j in range(len(cases))])
    ax.set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(cases)):
            if np.isfinite(grid[i, j]):
                ax.text(
                    j,
                    i,
                    f"{grid[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=6,
                    color="w" if grid[i, j] > 2 else "k",
                )
    fig.colorbar(im, ax=ax, label="log2(RMSE / best)")
    ax.set_title("best moving RMSE (a or b) / best method, per case", fontsize=9)
    fig.tight_layout()
    path = out / "rmse_relative.png"
    _save(fig, path)
    plt.close(fig)
    made.append(path.name)

    # 2. protocol c: lag vs RMSE
    crow = [r for r in result.rows if r.protocol == "c"]
    if crow:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for name in sorted({r.method for r in crow}):
            rs = [r for r in crow if r.method == name]
            ax.scatter([r.lag * 1e3 for r in rs], [r.rmse * 1e3 for r in rs], label=name, s=18)
        ax.set_xlabel("lag (ms)")
        ax.set_ylabel("moving RMSE (mm)")
        ax.set_yscale("log")
        ax.set_title(
            f"protocol (c): matched still jitter J/Jin = "
            f"{result.settings['jitter_ratio']:g}; one point per case"
        )
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / "matched_jitter_lag_rmse.png"
        _save(fig, path)
        plt.close(fig)
        made.append(path.name)

    # 3. per case: error norm over time of the best entry of each family (protocol a)
    for idx, case in enumerate(result.cases):
        fig, ax = plt.subplots(figsize=(8, 3.2))
        t = case.times
        ax.plot(
            t,
            np.linalg.norm(np.nan_to_num(case.noisy - case.truth), axis=1) * 1e3,
            color="0.8",
            lw=0.6,
            label="raw input",
        )
        families: dict[str, tuple[float, str]] = {}
        for m in result.methods:
            rows = result.select(case=case.name, method=m.name, protocol="a")
            if (
                rows
                and math.isfinite(rows[0].rmse)
                and (m.family not in families or rows[0].rmse < families[m.family][0])
            ):
                families[m.family] = (rows[0].rmse, m.name)
        for _, name in families.values():
            y = result.outputs.get((case.name, name))
            if y is not None:
                ax.plot(
                    t, np.linalg.norm(y - case.truth, axis=1) * 1e3, lw=0.8, label=f"{name} (a)"
                )
        ax.set_yscale("log")
        ax.set_ylim(0.01, None)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("|error| (mm)")
        ax.set_title(
            f"C{idx + 1} {case.name}: error over time, best default per family", fontsize=9
        )
        ax.legend(fontsize=6, ncol=3)
        fig.tight_layout()
        path = out / f"error_C{idx + 1}.png"
        _save(fig, path)
        plt.close(fig)
        made.append(path.name)
    return made
