"""``mlsstream bench --speed``: the speed figures of issue 9, measured side by side in one run.

* the 1 euro filter's pure-Python cost per 3-D sample (three scalar
  :class:`~mlsstream.peers.OneEuroFilter` per sample, the reference cost);
* mlsstream's streaming cost per sample, causal and fixed-lag, one tracker,
  windows of at most 32 samples (``capacity=32``), and the ratios to the
  1 euro cost (target <= 1): sample by sample (``update``, a ``Sample`` in and
  out) and in blocks of a source read (``update_block``, arrays in and out);
* offline throughput of ``smooth_timed`` in samples per second (target >= 200,000),
  in one thread and in as many as the process has cores (``workers``), at the
  streaming runs' time scale (two-sided windows of up to twice ``capacity``) and, in
  one thread, at half of it (windows of up to ``capacity`` + 1 samples, the target's
  size);
* 32 trackers at 1 kHz through one causal streaming smoother: per-frame
  latency (32 updates), median and p99 (target p99 < 1 ms);
* the same costs at automatic parameters (what a user gets by default: the
  time-scale ladders, a 256-sample ring, offline the second pass and the
  corner test) on a 120 Hz helix, outside the issue's targets, which are for
  32-sample windows at one time scale.

Wall-clock figures for a report, never assertions.  The clock is injectable.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mlsstream.bench.flops import FlopCount, count_flops, covariance_rate, exp_time, fastest
from mlsstream.config import SmootherConfig
from mlsstream.peers import OneEuroFilter
from mlsstream.sample import Sample


@dataclass
class SpeedResult:
    """Figures in seconds (per sample or per frame) and samples per second."""

    rate: float
    samples: int
    one_euro: float
    #: Ring capacity of the streaming and offline runs, samples (``window``).
    window: int = 32
    streaming: dict[str, float] = field(default_factory=dict)
    #: Per mode: seconds per sample through update_block, blocks of ``block`` samples.
    blocks: dict[str, float] = field(default_factory=dict)
    block: int = 0
    #: Offline samples per second in one thread, and in ``workers`` threads.
    offline_rate: float = float("nan")
    offline_rate_threads: float = float("nan")
    workers: int = 1
    #: Offline samples per second in one thread at half the time scale: two-sided
    #: windows of at most ``offline_window`` samples.
    offline_rate_half: float = float("nan")
    offline_window: int = 0
    frame_median: float = float("nan")
    frame_p99: float = float("nan")
    trackers: int = 0
    frames: int = 0
    #: Per mode: mean flops and exps per sample (see mlsstream.bench.flops).
    flops: dict[str, FlopCount] = field(default_factory=dict)
    #: Flops per second of the kernel's covariance loop alone, measured in the same run.
    arithmetic_rate: float = float("nan")
    #: Seconds per compiled exp call, measured in the same run.
    exp_cost: float = float("nan")
    #: Per mode (causal, fixed-lag: through ``update``; offline: ``smooth_timed``): seconds
    #: per sample at automatic parameters, on ``automatic_samples`` at ``automatic_rate``.
    automatic: dict[str, float] = field(default_factory=dict)
    #: Per mode: the flop count of those runs (see mlsstream.bench.flops).
    automatic_flops: dict[str, FlopCount] = field(default_factory=dict)
    automatic_rate: float = float("nan")
    automatic_samples: int = 0
    notes: list[str] = field(default_factory=list)


def _path(n: int, rate: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / rate
    p = np.column_stack([0.15 * np.cos(5 * t), 0.15 * np.sin(5 * t), 0.04 * t + 1.0])
    return t, p + np.random.default_rng(seed).normal(0, 0.001, p.shape)


def run_speed(
    *,
    samples: int = 3000,
    rate: float = 1000.0,
    trackers: int = 32,
    frames: int = 200,
    window: int = 32,
    block: int = 100,
    repeats: int = 3,
    automatic_samples: int = 1200,
    automatic_rate: float = 120.0,
    flop_queries: int = 40,
    clock: Callable[[], float] = time.perf_counter,
) -> SpeedResult:
    """Measure the figures above; smaller arguments give a quick (noisier) run.

    ``flop_queries``: the samples per mode whose work the flop model counts (each
    runs the slow reference estimate).

    Each whole-run figure (1 euro, streaming, offline) is the fastest of
    ``repeats`` runs, the usual guard against a shared machine's hiccups.
    """
    t, p = _path(samples, rate)
    rows = [tuple(map(float, r)) for r in p]
    times = t.tolist()

    def one_euro() -> None:
        filters = [OneEuroFilter(rate, 1.0, 0.0, 1.0) for _ in range(3)]
        for ti, (x, y, z) in zip(times, rows, strict=True):
            filters[0](x, ti)
            filters[1](y, ti)
            filters[2](z, ti)

    res = SpeedResult(
        rate=rate,
        samples=samples,
        one_euro=fastest(one_euro, repeats, clock) / samples,
        window=window,
    )
    try:
        from mlsstream.offline import smooth_timed
        from mlsstream.smoother import StreamingSmoother
    except ImportError as err:
        res.notes.append(f"mlsstream streaming/offline not available: {err}")
        return res
    time_scale = window / (3.0 * rate)  # the causal window's past span fills the ring
    settings = {
        "causal": {"mode": "causal"},
        "fixed-lag": {"mode": "fixed-lag", "lag": (window // 4) / rate},
    }
    stream = [Sample(ti, r) for ti, r in zip(t.tolist(), rows, strict=True)]
    for kw in settings.values():  # warm-up: load the compiled kernel before timing
        warm = StreamingSmoother(capacity=window, time_scale=time_scale, **kw)
        for s in stream[:50]:
            warm.update(s)
    smooth_timed(t[:50], p[:50], mode="offline", capacity=window, time_scale=time_scale)
    for name, kw in settings.items():

        def streaming(kw=kw) -> None:
            sm = StreamingSmoother(capacity=window, time_scale=time_scale, **kw)
            for s in stream:
                sm.update(s)
            sm.flush()

        res.streaming[name] = fastest(streaming, repeats, clock) / samples

        def blocks(kw=kw) -> None:
            sm = StreamingSmoother(capacity=window, time_scale=time_scale, **kw)
            for i in range(0, samples, block):
                sm.update_block(t[i : i + block], p[i : i + block])
            sm.flush_block()

        res.blocks[name] = fastest(blocks, repeats, clock) / samples
    res.block = block

    from mlsstream.kernel import default_workers

    res.workers = default_workers()
    for workers in (1, res.workers):

        def offline(workers: int = workers) -> None:
            smooth_timed(
                t, p, mode="offline", capacity=window, time_scale=time_scale, workers=workers
            )

        rate = samples / fastest(offline, repeats, clock)
        if workers == 1:
            res.offline_rate = rate
        res.offline_rate_threads = rate

    def offline_half() -> None:
        smooth_timed(t, p, mode="offline", capacity=window, time_scale=time_scale / 2, workers=1)

    res.offline_rate_half = samples / fastest(offline_half, repeats, clock)
    res.offline_window = 2 * (window // 2) + 1  # a half span of window / 2 samples a side
    sm = StreamingSmoother(mode="causal", capacity=window, time_scale=time_scale)
    ids = [str(k) for k in range(trackers)]
    offsets = np.random.default_rng(5).normal(0, 0.2, (trackers, 3))
    lat = []
    for f in range(frames):
        base = rows[f % samples]
        frame = [
            Sample(f / rate, (base[0] + o[0], base[1] + o[1], base[2] + o[2]), tracker=i)
            for i, o in zip(ids, offsets, strict=True)
        ]
        start = clock()
        for s in frame:
            sm.update(s)
        lat.append(clock() - start)
    res.trackers, res.frames = trackers, frames
    res.frame_median = float(np.median(lat))
    res.frame_p99 = float(np.percentile(lat, 99))
    for name, kw in {**settings, "offline": {"mode": "offline"}}.items():
        cfg = SmootherConfig(capacity=window, time_scale=time_scale, **kw)  # type: ignore[arg-type]
        res.flops[name] = count_flops(t, p, cfg, queries=flop_queries)
    res.notes.append(
        f"1 euro, streaming, offline, rate and exp figures: the fastest of {max(1, repeats)} "
        "runs each"
    )
    res.notes.append(
        "the flop model (mlsstream.bench.flops) counts the MLS estimate, the noise level and "
        "the Hampel statistics (streaming: cached per ring slot), the still-tracker "
        "candidate, and offline the automatic corner test (one corner statistic per sample)"
    )
    res.arithmetic_rate = covariance_rate(window, repeats=repeats, clock=clock)
    res.exp_cost = exp_time(repeats=repeats, clock=clock)
    _automatic(res, automatic_samples, automatic_rate, repeats, flop_queries, clock)
    return res


def _automatic(
    res: SpeedResult, samples: int, rate: float, repeats: int, queries: int, clock
) -> None:
    """Fill ``res.automatic``: each mode at its default parameters (fixed lag 50 ms)."""
    from mlsstream.offline import smooth_timed
    from mlsstream.smoother import StreamingSmoother

    t, p = _path(samples, rate)
    stream = [Sample(ti, tuple(map(float, r))) for ti, r in zip(t.tolist(), p, strict=True)]
    modes: dict[str, dict[str, Any]] = {
        "causal": {"mode": "causal"},
        "fixed-lag": {"mode": "fixed-lag", "lag": 0.05},
    }
    for name, kw in modes.items():

        def streaming(kw=kw) -> None:
            sm = StreamingSmoother(**kw)
            for s in stream:
                sm.update(s)
            sm.flush()

        res.automatic[name] = fastest(streaming, repeats, clock) / samples

    for workers in sorted({1, res.workers}):

        def offline(workers: int = workers) -> None:
            smooth_timed(t, p, mode="offline", workers=workers)

        name = "offline" if workers == 1 else f"offline, {workers} threads"
        res.automatic[name] = fastest(offline, repeats, clock) / samples
    res.automatic_rate, res.automatic_samples = rate, samples
    interval = float(np.median(np.diff(t)))  # the automatic limits, as the drivers set them
    for name, kw in {**modes, "offline": {"mode": "offline"}}.items():
        cfg = SmootherConfig(**kw).for_interval(interval)
        if t[-1] - t[0] > 2.0 * cfg.past_span + cfg.lag:  # whole windows to count
            res.automatic_flops[name] = count_flops(t, p, cfg, queries=queries)


def render_speed(res: SpeedResult, *, machine: dict[str, str], command: str, date: str) -> str:
    """The speed report (Markdown)."""
    us = 1e6
    lines = [
        "# mlsstream speed benchmark",
        "",
        f"- Command: `{command}`",
        f"- Date: {date}",
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, {machine['platform']}",
        (
            f"- Software: Python {machine['python']}, NumPy {machine['numpy']}, "
            f"mlsstream commit {machine['commit']}"
        ),
        (
            f"- Input: helix at {res.rate:g} Hz, {res.samples} samples, windows of at most "
            f"{res.window} samples (capacity {res.window})"
        ),
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| 1 euro, pure Python, per 3-D sample | {res.one_euro * us:.2f} us | reference |",
    ]
    for name, v in res.streaming.items():
        lines.append(
            f"| mlsstream streaming {name}, per sample | {v * us:.2f} us | "
            f"ratio to 1 euro {v / res.one_euro:.2f} (target <= 1) |"
        )
    for name, v in res.blocks.items():
        lines.append(
            f"| mlsstream streaming {name}, blocks of {res.block} (update_block), per sample | "
            f"{v * us:.2f} us | ratio to 1 euro {v / res.one_euro:.2f} (target <= 1) |"
        )
    if np.isfinite(res.offline_rate):
        lines.append(
            f"| mlsstream offline throughput, one thread | {res.offline_rate:,.0f} samples/s | "
            ">= 200,000 samples/s |"
        )
    if np.isfinite(res.offline_rate_half):
        lines.append(
            f"| mlsstream offline throughput, one thread, two-sided windows of at most "
            f"{res.offline_window} samples (half the time scale) | "
            f"{res.offline_rate_half:,.0f} samples/s | >= 200,000 samples/s |"
        )
    if res.workers > 1 and np.isfinite(res.offline_rate_threads):
        lines.append(
            f"| mlsstream offline throughput, {res.workers} threads (the default: one a core) | "
            f"{res.offline_rate_threads:,.0f} samples/s | >= 200,000 samples/s |"
        )
    if res.frames:
        lines.append(
            f"| {res.trackers} trackers at {res.rate:g} Hz, per frame, median | "
            f"{res.frame_median * 1e3:.3f} ms | |"
        )
        lines.append(
            f"| {res.trackers} trackers at {res.rate:g} Hz, per frame, p99 | "
            f"{res.frame_p99 * 1e3:.3f} ms | < 1 ms |"
        )
    if res.flops and np.isfinite(res.arithmetic_rate):
        costs = dict(res.streaming)
        if np.isfinite(res.offline_rate):
            costs["offline"] = 1.0 / res.offline_rate
        lines += [
            "",
            "## Arithmetic limit",
            "",
            (
                f"Flop model of `mlsstream.bench.flops`; achievable rate for this code shape "
                f"(the kernel's covariance loop alone, same run): "
                f"{res.arithmetic_rate / 1e9:.2f} Gflop/s; one exp: {res.exp_cost * 1e9:.1f} ns. "
                "limit = flops / rate + exps x exp cost."
            ),
            "",
            (
                "| mode | window samples | projections | fixed-point iterations | flops | exp | "
                "limit | measured | measured / limit (target <= 3) | in blocks | "
                "in blocks / limit |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, fc in res.flops.items():
            limit = fc.flops / res.arithmetic_rate + fc.exps * res.exp_cost
            cost = costs.get(name, float("nan"))
            blocked = res.blocks.get(name, float("nan"))
            lines.append(
                f"| {name} | {fc.window:.1f} | {fc.projections:.2f} | {fc.iterations:.1f} | "
                f"{fc.flops:,.0f} | {fc.exps:.0f} | {limit * us:.2f} us | {cost * us:.2f} us | "
                f"{cost / limit:.2f} | {blocked * us:.2f} us | {blocked / limit:.2f} |"
            )
    if res.automatic:
        lines += [
            "",
            "## At automatic parameters",
            "",
            (
                f"What a user gets by default (time-scale ladders, a 256-sample ring; offline "
                f"also the second pass and the corner test): helix at {res.automatic_rate:g} Hz, "
                f"{res.automatic_samples} samples, fixed lag 50 ms; outside the targets above, "
                "which are for 32-sample windows at one time scale. The limit is approximate "
                "here: the flop count (mlsstream.bench.flops.count_flops) leaves out the offline "
                "second pass (about a seventh of an offline sample's time) and counts the line "
                "fits of the streaming modes' second ladder, which the kernel takes from the first."
            ),
            "",
            (
                "| mode | per sample | samples/s | ratio to 1 euro | window samples | "
                "projections | flops | exp | limit | measured / limit |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, v in res.automatic.items():
            fc = res.automatic_flops.get(name)
            cells = ["—"] * 6
            if fc is not None and np.isfinite(res.arithmetic_rate):
                limit = fc.flops / res.arithmetic_rate + fc.exps * res.exp_cost
                cells = [
                    f"{fc.window:.1f}", f"{fc.projections:.1f}", f"{fc.flops:,.0f}",
                    f"{fc.exps:.0f}", f"{limit * us:.1f} us", f"{v / limit:.2f}",
                ]  # fmt: skip
            lines.append(
                f"| {name} | {v * us:.1f} us | {1.0 / v:,.0f} | {v / res.one_euro:.1f} | "
                + " | ".join(cells)
                + " |"
            )
    lines += [""] + [f"- {n}" for n in res.notes] + [""]
    return "\n".join(lines)
