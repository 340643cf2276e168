"""Load benchmark of the live pipeline: many trackers at a high rate, on one core.

Usage::

    python scripts/bench_pipeline.py [--trackers 32] [--rate 1000] [--duration 60]
                                     [--smoother raw|fixed-lag|causal|all] [--lag 0.05]
                                     [--sink URL ...] [--cores 1]

A synthetic source emits ``trackers`` noisy helices, each at ``rate`` Hz, paced
by absolute deadlines (every tracker's sample of one tick in a burst, like a
mocap frame).  The samples go through :func:`mlsstream.pipeline.run` with the
chosen smoother into a counting callback sink (plus any ``--sink``).  The
process is pinned to ``cores`` CPUs (default one) with ``sched_setaffinity``.

Printed per smoother: offered and sustained rates (samples/s), the pipeline
latency (reader got the triggering input -> sink write returned) median and
p99, the input-queue drops (the smoother could not keep up; drop-oldest) and
sink drops, and the full accounting.  ``raw`` measures the plumbing alone.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mlsstream.pipeline import PassThroughSmoother, run
from mlsstream.sample import Sample
from mlsstream.sinks import CallbackSink, open_sinks
from mlsstream.sources import SourceStats


class SyntheticSource:
    """``trackers`` noisy helices at ``rate`` Hz for ``duration`` s, paced by absolute deadlines."""

    def __init__(self, trackers: int, rate: float, duration: float, noise: float = 0.001,
                 seed: int = 7) -> None:
        self.trackers = trackers
        self.rate = rate
        self.duration = duration
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.stats = SourceStats()
        self._closed = threading.Event()
        self.late_ticks = 0

    def __iter__(self):
        ids = [f"trk{i:02d}" for i in range(self.trackers)]
        phase = np.linspace(0, 2 * np.pi, self.trackers, endpoint=False)
        ticks = int(self.duration * self.rate)
        start = time.monotonic()
        for k in range(ticks):
            if self._closed.is_set():
                return
            t = k / self.rate
            deadline = start + t
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.late_ticks += 1
            angle = 2.0 * t + phase
            points = np.column_stack([0.2 * np.cos(angle), 0.2 * np.sin(angle),
                                      1.0 + 0.05 * np.sin(0.5 * t + phase)])
            points += self.rng.normal(0.0, self.noise, points.shape)
            for tracker, p in zip(ids, points.tolist(), strict=True):
                self.stats.accept()
                yield Sample(t, (p[0], p[1], p[2]), tracker)

    def close(self) -> None:
        self._closed.set()


def bench(kind: str, args: argparse.Namespace) -> str:
    """Run one configuration; return the report text."""
    if kind == "raw":
        smoother = PassThroughSmoother()
    else:
        from mlsstream.smoother import StreamingSmoother

        params = {"mode": kind, "lag": args.lag, "bandwidth": args.bandwidth}
        if args.time_scale is not None:
            params["time_scale"] = args.time_scale
        smoother = StreamingSmoother(**params)
    count = [0]

    def counted(_sample: Sample) -> None:
        count[0] += 1

    sinks = [CallbackSink(counted), *open_sinks(args.sink or [])]
    source = SyntheticSource(args.trackers, args.rate, args.duration)
    cpu0 = time.process_time()
    stats = run(source, smoother, sinks, queue_size=args.queue_size,
                sink_queue_size=args.queue_size)
    cpu = time.process_time() - cpu0
    offered = args.trackers * args.rate
    lat = stats.latency
    lines = [
        f"== smoother {kind}"
        + (f" (lag {args.lag} s, bandwidth {args.bandwidth} m, time scale "
           f"{args.time_scale or 'automatic'})" if kind != "raw" else ""),
        (f"offered {offered:.0f} samples/s ({args.trackers} trackers x {args.rate:.0f} Hz) for "
        f"{args.duration:.0f} s; source late on {source.late_ticks} of "
        f"{int(args.duration * args.rate)} ticks"),
        (f"sustained {stats.emitted / stats.seconds:.0f} samples/s emitted "
        f"({stats.emitted} in {stats.seconds:.1f} s), CPU {cpu:.1f} s"),
        (f"latency median {lat.quantile(0.5) * 1e3:.3f} ms, p99 {lat.quantile(0.99) * 1e3:.3f} ms "
        f"(pipeline only; a fixed lag adds its {args.lag if kind == 'fixed-lag' else 0} s)"),
        (f"drops: input queue {stats.dropped.get('input_queue_full', 0)} "
        f"({100 * stats.dropped.get('input_queue_full', 0) / max(stats.received, 1):.1f} % of "
        f"received), sinks {[s.dropped for s in stats.sinks]}"),
        stats.summary(),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trackers", type=int, default=32)
    parser.add_argument("--rate", type=float, default=1000.0, help="Hz per tracker")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per configuration")
    parser.add_argument("--smoother", choices=("raw", "fixed-lag", "causal", "all"), default="all")
    parser.add_argument("--lag", type=float, default=0.05, help="fixed lag in seconds")
    parser.add_argument("--bandwidth", type=float, default=0.005, help="metres")
    parser.add_argument("--time-scale", type=float, help="seconds (default: automatic)")
    parser.add_argument("--queue-size", type=int, default=8192)
    parser.add_argument("--sink", action="append", help="extra sink URL (e.g. udp://127.0.0.1:9870)")
    parser.add_argument("--cores", type=int, default=1, help="pin to this many CPUs (0: no pinning)")
    args = parser.parse_args(argv)
    if args.cores and hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))[: args.cores]
        os.sched_setaffinity(0, cpus)
        print(f"pinned to CPU {cpus}", flush=True)
    kinds = ("raw", "fixed-lag") if args.smoother == "all" else (args.smoother,)
    for kind in kinds:
        print(bench(kind, args), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
