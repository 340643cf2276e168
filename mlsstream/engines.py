"""The two implementations of the local estimate behind one interface: compiled and reference.

``compiled`` is the numba kernel (:mod:`mlsstream.kernel`), ``reference``
the slow, obvious numpy code (:mod:`mlsstream.local`) it is tested against.
Both answer the same three questions, so the drivers (:mod:`mlsstream.offline`)
choose once and never branch again.  The streaming smoother's compiled path
is its own state machine, :class:`mlsstream.kernel.StreamTracks`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt

from mlsstream.config import SmootherConfig
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, FloatArray

#: Names of the implementations.
ENGINES = ("compiled", "reference")


class Engine(Protocol):
    """What a driver needs from an implementation of the local estimate."""

    def noise(self, times: FloatArray, points: FloatArray) -> float:
        """Robust per-axis noise standard deviation (metres) of a sampled path."""
        ...

    def estimate(
        self,
        times: FloatArray,
        points: FloatArray,
        k: int,
        *,
        noise: float,
        config: SmootherConfig,
        virtual: bool = False,
    ) -> tuple[FloatArray, int, float, float]:
        """Smoothed position (3,) of sample ``k`` of a window, metres, its flags, and the
        time scale (seconds) and bandwidth (metres) used."""
        ...

    def segment(
        self,
        times: FloatArray,
        points: FloatArray,
        *,
        noise: float,
        config: SmootherConfig,
        workers: int | None = None,
    ) -> tuple[FloatArray, npt.NDArray[np.int64], FloatArray, FloatArray]:
        """Two-sided smoothing of a gap-free segment: points (n, 3), flags, time scales
        (seconds) and bandwidths (metres) per sample; ``workers`` threads where the
        implementation can use them (None: its default)."""
        ...


class ReferenceEngine:
    """The numpy reference: :func:`mlsstream.local.estimate`, one window at a time."""

    def noise(self, times: FloatArray, points: FloatArray) -> float:
        from mlsstream.local import robust_noise

        return robust_noise(times, points)

    def estimate(self, times, points, k, *, noise, config, virtual=False):
        from mlsstream.local import estimate

        est = estimate(times, points, k, noise=noise, config=config, virtual=virtual)
        return est.point, int(est.flags), est.time_scale, est.bandwidth

    def segment(self, times, points, *, noise, config, workers=None):
        from mlsstream.local import GAMMA, estimate, segment_corner_statistics, smoothed_scales

        corners = (
            segment_corner_statistics(times, points, noise, GAMMA * config.smoothness)
            if config.automatic_corners
            else None
        )
        n = times.size
        out = np.empty((n, 3))
        flags = np.zeros(n, dtype=np.int64)
        scales = np.empty(n)
        bws = np.empty(n)
        two = np.empty(n)
        lo = np.searchsorted(times, times - config.past_span, side="left")
        hi = np.searchsorted(times, times + config.past_span, side="right")

        def one(j: int, two_sided_scale: float | None = None) -> None:
            a, b = lo[j], hi[j]
            est = estimate(
                times[a:b],
                points[a:b],
                j - a,
                noise=noise,
                config=config,
                corner_stats=None if corners is None else corners[a:b],
                two_sided_scale=two_sided_scale,
            )
            out[j], flags[j] = est.point, int(est.flags)
            scales[j], bws[j], two[j] = est.time_scale, est.bandwidth, est.two_sided_scale

        for j in range(n):
            one(j)
        if config.smooths_scales:  # the second pass (local.smoothed_scales)
            second = smoothed_scales(times, two, (flags & int(Flag.OUTLIER)) == 0, corners)
            for j in np.flatnonzero(np.isfinite(second)):
                one(int(j), float(second[j]))
        return out, flags, scales, bws


class CompiledEngine:
    """The numba kernel; a whole segment runs in one compiled loop."""

    def noise(self, times: FloatArray, points: FloatArray) -> float:
        from mlsstream import kernel

        return kernel.robust_noise(times, points)

    def estimate(self, times, points, k, *, noise, config, virtual=False):
        from mlsstream import kernel

        point, flags, h, s, _g = kernel.estimate(
            times,
            points,
            k,
            noise=noise,
            config=config,
            workspace=kernel.Workspace(times.size),
            virtual=virtual,
        )
        return point.copy(), flags, h, s

    def segment(self, times, points, *, noise, config, workers=None):
        from mlsstream import kernel

        return kernel.smooth_segment(
            times, points, noise=noise, config=config, workers=workers
        )


def get_engine(name: str) -> Engine:
    """The engine called ``name`` (one of :data:`ENGINES`)."""
    if name == "compiled":
        return CompiledEngine()
    if name == "reference":
        return ReferenceEngine()
    raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got {name!r}")
