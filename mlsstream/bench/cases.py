"""Benchmark cases: ground-truth paths, noisy inputs and their impairments.

Synthetic paths are generated here from seeded generators; real paths come
from ../shared/data when it is present (see :func:`shared_data_dir`) and get
noise added, since the recordings themselves are already clean.

Every case holds the truth and the input at the same sample times, plus the
masks the metrics need: ``still`` (stationary samples, for jitter), ``moving``,
``gap`` (input missing, ground truth known), and the indices of true corners
and of injected spikes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mlsstream.sample import FloatArray

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

#: Margin (s) cut from each end of a hold before it counts as still: filters
#: still settling after motion stops, or anticipating it, are not jitter.
STILL_MARGIN = 0.3
#: Seconds of still input before a synthetic case's opening hold, never scored: the
#: filters' warm-up.  Without it the matched-jitter protocol measured the opening hold
#: from 0.3 s, before a long causal window (44 samples at 60 Hz: 0.73 s) had filled,
#: and tuned such peers to twice the smoothing (and error) they needed.
LEAD_IN = 1.0


@dataclass(frozen=True)
class Case:
    """One benchmark input with its ground truth.

    Attributes
    ----------
    name : str
        Short identifier, e.g. ``"reach-120hz-2mm"``.
    description : str
        One line: path, rate, noise and impairments.
    kind : str
        ``"synthetic"`` or ``"real"``.
    times : (n,) ndarray
        Sample times in seconds, strictly increasing (jittered when so stated).
    truth : (n, 3) ndarray
        Ground-truth positions at ``times``, metres.
    noisy : (n, 3) ndarray
        The filters' input, metres; NaN rows are dropouts.
    sigma : float
        Standard deviation of the added Gaussian noise per axis, metres.
    rate : float
        Nominal sampling rate in Hz.
    still, moving, gap : (n,) bool ndarrays
        Stationary samples (jitter), moving samples (RMSE, lag), missing input.
    corners, spikes : (k,) int ndarrays
        Sample indices of true sharp corners and of injected spikes.
    tags : frozenset of str
        ``"corner"``, ``"spike"``, ``"gap"``, ``"time-jitter"``, ``"real-gaps"``.
    source : str
        Where the truth came from (generator or file).
    spec : SyntheticSpec or None
        The recipe of a synthetic case (None for a recording).
    lead_in : int
        Samples of still input at the start that no metric scores (:data:`LEAD_IN`).
    """

    name: str
    description: str
    kind: str
    times: FloatArray
    truth: FloatArray
    noisy: FloatArray
    sigma: float
    rate: float
    still: BoolArray
    moving: BoolArray
    gap: BoolArray
    corners: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    spikes: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    tags: frozenset[str] = frozenset()
    source: str = ""
    spec: SyntheticSpec | None = None
    lead_in: int = 0

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.times)

    @property
    def duration(self) -> float:
        """Duration in seconds."""
        return float(self.times[-1] - self.times[0])

    @property
    def valid(self) -> BoolArray:
        """Samples whose input is present."""
        return ~self.gap

    @property
    def scored(self) -> BoolArray:
        """The samples the bench's RMSE is over: moving, input present, no injected spike."""
        return self.moving & self.valid & ~self.spike_mask

    @property
    def still_first(self) -> BoolArray:
        """The first stationary run only: a purely stationary input, before any motion.

        The matched-jitter protocol uses it, so that a sluggish filter still
        catching up after motion does not count as jitter.
        """
        from mlsstream.metrics import _runs

        m = np.zeros(self.n, dtype=bool)
        runs = _runs(self.still)
        if runs:
            m[runs[0][0] : runs[0][1]] = True
        return m

    @property
    def spike_mask(self) -> BoolArray:
        """Samples carrying an injected spike."""
        m = np.zeros(self.n, dtype=bool)
        m[self.spikes] = True
        return m


# ----------------------------------------------------------------- generators


def _hold_masks(
    t: FloatArray, holds: list[tuple[float, float]], margin: float = STILL_MARGIN
) -> tuple[BoolArray, BoolArray]:
    still = np.zeros(len(t), dtype=bool)
    moving = np.ones(len(t), dtype=bool)
    for a, b in holds:
        inside = (t >= a) & (t <= b)
        moving &= ~inside
        still |= (t >= a + margin) & (t <= b - margin)
    return still, moving


def _sample_times(rate: float, duration: float, jitter: float, rng: np.random.Generator):
    n = round(duration * rate) + 1
    t = np.arange(n) / rate
    if jitter > 0:
        t = t + rng.uniform(-jitter, jitter, n) / rate
        t -= t[0]
    return t


def min_jerk(s: FloatArray) -> FloatArray:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on ``s`` clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def reaches(t: FloatArray, rng: np.random.Generator, *, hold: float = 1.0):
    """Minimum-jerk reaches between random targets, with holds between them.

    Returns ``(truth, holds)``; reaches last 0.6 to 0.9 s over 0.15 to 0.35 m,
    holds between reaches 0.8 s, the first and last hold ``hold`` seconds.
    """
    end = float(t[-1])
    p = np.zeros((len(t), 3))
    start = np.array([0.0, 0.0, 1.0])
    p[:] = start
    holds = [(0.0, hold)]
    now, here = hold, start
    while True:
        dur = rng.uniform(0.6, 0.9)
        if now + dur + hold > end:
            break
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        there = here + rng.uniform(0.15, 0.35) * direction
        s = min_jerk((t - now) / dur)[:, None]
        active = t >= now
        p[active] = (here + s * (there - here))[active]
        now, here = now + dur, there
        gap = 0.8 if now + 0.8 + 0.6 + hold <= end else end - now
        holds.append((now, min(now + gap, end)))
        now += gap
    return p, _merge(holds)


def _merge(holds):
    out = []
    for a, b in sorted(holds):
        if out and a <= out[-1][1] + 1e-9:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def helix(tau: FloatArray, *, speed: float, radius: float = 0.15, climb: float = 0.04):
    """Helix about z with horizontal speed ``speed`` m/s, climbing ``climb`` m/s."""
    w = speed / radius
    return np.column_stack([radius * np.cos(w * tau), radius * np.sin(w * tau), climb * tau])


def lissajous(tau: FloatArray, *, scale: float = 1.0):
    """Lissajous hand motion (0.5, 0.8 and 0.3 Hz), peak speed about 0.9 m/s at scale 1."""
    return scale * np.column_stack(
        [
            0.22 * np.sin(2 * np.pi * 0.5 * tau),
            0.14 * np.sin(2 * np.pi * 0.8 * tau + 0.7),
            0.10 * np.sin(2 * np.pi * 0.3 * tau),
        ]
    )


def polygon(
    tau: FloatArray,
    rng: np.random.Generator,
    *,
    speed: float = 0.4,
    sides: int = 5,
    radius: float = 0.15,
):
    """Hand-drawn closed polygon at constant speed; returns ``(truth, corner_times)``.

    Vertices sit on a circle with angles and radii perturbed (the hand), in a
    slightly tilted plane; the pen keeps ``speed`` m/s through the corners.
    """
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False) + rng.uniform(-0.25, 0.25, sides)
    rad = radius * rng.uniform(0.8, 1.2, sides)
    v = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), 0.02 * rng.normal(size=sides)])
    v = np.vstack([v, v[:1]])
    seg = np.linalg.norm(np.diff(v, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    s = (speed * tau) % arc[-1]
    loops = np.floor(speed * tau / arc[-1])
    j = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, sides - 1)
    u = (s - arc[j]) / seg[j]
    p = v[j] + u[:, None] * (v[j + 1] - v[j])
    total = speed * float(tau.max())
    corner_arcs = [k * arc[-1] + a for k in range(int(loops.max()) + 2) for a in arc[:-1]]
    corner_times = np.array([c / speed for c in corner_arcs if 0 < c < total])
    return p, corner_times


def wander(tau: FloatArray, rng: np.random.Generator, *, band: float = 1.5, rms: float = 0.08):
    """Band-limited random wander: random-phase sinusoids below ``band`` Hz, RMS ``rms`` m/axis."""
    freqs = np.linspace(0.1, band, 25)
    out = np.zeros((len(tau), 3))
    for a in range(3):
        amp = rng.normal(size=len(freqs)) / np.sqrt(freqs)
        ph = rng.uniform(0, 2 * np.pi, len(freqs))
        out[:, a] = np.sum(amp * np.sin(2 * np.pi * freqs * tau[:, None] + ph), axis=1)
    ref = np.linspace(0, float(tau.max()), 2000)
    scale = 0
    for a in range(3):
        amp_ref = np.interp(ref, tau, out[:, a])
        scale += np.var(amp_ref)
    return out * rms / np.sqrt(scale / 3)


# ----------------------------------------------------------------- impairments


def add_spikes(noisy: FloatArray, idx: IntArray, amplitude: float, rng: np.random.Generator):
    """Add a spike of ``amplitude`` metres in a random direction at each index."""
    out = noisy.copy()
    d = rng.normal(size=(len(idx), 3))
    out[idx] += amplitude * d / np.linalg.norm(d, axis=1, keepdims=True)
    return out


def pick_moving(moving: BoolArray, count: int, rng: np.random.Generator, *, spacing: int):
    """``count`` distinct moving indices at least ``spacing`` samples apart (seeded)."""
    cand = np.nonzero(moving)[0]
    cand = cand[(cand > spacing) & (cand < len(moving) - spacing)]
    chosen: list[int] = []
    for i in rng.permutation(cand):
        if all(abs(int(i) - c) >= spacing for c in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return np.array(sorted(chosen), dtype=np.intp)


# ----------------------------------------------------------------- synthetic cases


@dataclass(frozen=True)
class SyntheticSpec:
    """Recipe of a synthetic case (see :func:`make_synthetic`)."""

    path: str
    rate: float
    sigma: float
    duration: float = 7.0
    speed: float = 0.8
    spikes: int = 0
    spike_amplitude: float = 0.05
    dropouts: int = 0
    dropout_length: float = 0.1
    time_jitter: float = 0.0
    seed: int = 0

    @property
    def name(self) -> str:
        extra = ""
        if self.spikes:
            extra += "-spikes"
        if self.dropouts:
            extra += f"-gaps{round(self.dropout_length * 1000)}ms"
        if self.time_jitter:
            extra += "-tjitter"
        speed = f"-{self.speed:g}mps" if self.path in ("helix", "polygon") else ""
        return f"{self.path}{speed}-{self.rate:g}hz-{self.sigma * 1000:g}mm{extra}"


def make_synthetic(spec: SyntheticSpec) -> Case:
    """Build a synthetic case: hold, motion, hold (reaches hold in between too).

    The holds last 1.5 s, or a quarter of the duration when that is shorter; before
    them, :data:`LEAD_IN` seconds of still input that no metric scores.
    """
    rng = np.random.default_rng([spec.seed, int(spec.rate), int(spec.sigma * 1e6)])
    t = _sample_times(spec.rate, spec.duration, spec.time_jitter, rng)
    hold = min(1.5, spec.duration / 4.0)
    start, stop = hold, float(t[-1]) - hold
    tau = _motion_time(t, start, stop)
    corners = np.zeros(0, dtype=np.intp)
    tags: set[str] = set()
    if spec.path == "reach":
        truth, holds = reaches(t, rng, hold=hold)
    else:
        holds = [(0.0, start), (stop, float(t[-1]))]
        if spec.path == "helix":
            truth = helix(tau, speed=spec.speed)
        elif spec.path == "lissajous":
            truth = lissajous(tau)
        elif spec.path == "wander":
            truth = wander(tau, rng)
        elif spec.path == "polygon":
            # constant speed through the corners: no easing on the polygon
            tau = np.clip(t, start, stop) - start
            truth, ctimes = polygon(tau, rng, speed=spec.speed)
            corners = np.array([int(np.argmin(np.abs(tau - c))) for c in ctimes], dtype=np.intp)
            corners = corners[(corners > 5) & (corners < len(t) - 5)]
            tags.add("corner")
        else:
            raise ValueError(f"unknown synthetic path {spec.path!r}")
    truth = truth + np.array([0.0, 0.0, 1.0]) * (spec.path != "reach")
    still, moving = _hold_masks(t, holds, margin=min(STILL_MARGIN, hold / 4.0))
    noisy = truth + rng.normal(0.0, spec.sigma, truth.shape)
    spikes = np.zeros(0, dtype=np.intp)
    if spec.spikes:
        spikes = pick_moving(moving, spec.spikes, rng, spacing=int(spec.rate * 0.3))
        noisy = add_spikes(noisy, spikes, spec.spike_amplitude, rng)
        tags.add("spike")
    gap = np.zeros(len(t), dtype=bool)
    if spec.dropouts:
        length = round(spec.dropout_length * spec.rate)
        starts = pick_moving(moving, spec.dropouts, rng, spacing=int(spec.rate * 0.6))
        for s in starts:
            gap[s : s + length] = True
        noisy[gap] = np.nan
        tags.add("gap")
    if spec.time_jitter:
        tags.add("time-jitter")
    t, truth, noisy, masks, (corners, spikes) = _lead_in(
        spec, t, truth, noisy, (still, moving, gap), (corners, spikes)
    )
    still, moving, gap = masks
    parts = [f"{spec.path} at {spec.rate:g} Hz", f"{spec.sigma * 1000:g} mm noise"]
    if spec.path in ("helix", "polygon"):
        parts[0] += f", {spec.speed:g} m/s"
    if spec.spikes:
        parts.append(f"{len(spikes)} spikes of {spec.spike_amplitude * 100:g} cm")
    if spec.dropouts:
        parts.append(f"{spec.dropouts} dropouts of {spec.dropout_length * 1000:g} ms")
    if spec.time_jitter:
        parts.append(f"timestamp jitter +-{spec.time_jitter * 100:g} %")
    return Case(
        name=spec.name,
        description=", ".join(parts),
        kind="synthetic",
        times=t,
        truth=truth,
        noisy=noisy,
        sigma=spec.sigma,
        rate=spec.rate,
        still=still & ~gap,
        moving=moving,
        gap=gap,
        corners=corners,
        spikes=spikes,
        tags=frozenset(tags),
        source=f"mlsstream.bench.cases.{spec.path} (seed {spec.seed})",
        spec=spec,
        lead_in=round(LEAD_IN * spec.rate),
    )


def _lead_in(
    spec: SyntheticSpec,
    t: FloatArray,
    truth: FloatArray,
    noisy: FloatArray,
    masks: tuple[BoolArray, ...],
    indices: tuple[IntArray, ...],
) -> tuple[FloatArray, FloatArray, FloatArray, tuple[BoolArray, ...], tuple[IntArray, ...]]:
    """Put :data:`LEAD_IN` seconds of still input (at the first true position) before a case.

    Its noise comes from a generator of its own, so the rest of the case (truth, noise,
    spikes, dropouts) is the same as without it; masks are False over it, indices shift.
    """
    k = round(LEAD_IN * spec.rate)
    rng = np.random.default_rng([spec.seed, int(spec.rate), int(spec.sigma * 1e6), 1])
    lead = np.repeat(truth[:1], k, axis=0)
    times = np.concatenate([np.arange(k) / spec.rate, t + k / spec.rate])
    pad = np.zeros(k, dtype=bool)
    return (
        times,
        np.concatenate([lead, truth]),
        np.concatenate([lead + rng.normal(0.0, spec.sigma, lead.shape), noisy]),
        tuple(np.concatenate([pad, m]) for m in masks),
        tuple(np.asarray(i, dtype=np.intp) + k for i in indices),
    )


def _motion_time(t: FloatArray, start: float, stop: float, ramp: float = 0.4) -> FloatArray:
    """tau(t): 0 before ``start``, speed easing 0 -> 1 -> 0 (smoothstep ramps), constant after."""
    dt = np.diff(t, prepend=t[0])
    mid = 0.5 * (t + np.r_[t[0], t[:-1]])
    up = np.clip((mid - start) / ramp, 0.0, 1.0)
    down = np.clip((stop - mid) / ramp, 0.0, 1.0)
    speed = (3 * up**2 - 2 * up**3) * (3 * down**2 - 2 * down**3)
    speed[(mid < start) | (mid > stop)] = 0.0
    return np.cumsum(speed * dt)


def synthetic_specs(quick: bool = False) -> list[SyntheticSpec]:
    """The synthetic cases of the default (or ``--quick``) run."""
    if quick:
        return [
            SyntheticSpec("reach", 120, 0.002, duration=5.5),
            SyntheticSpec("polygon", 120, 0.002, duration=4.5, speed=0.4),
            SyntheticSpec("lissajous", 120, 0.002, duration=4.5, dropouts=2),
        ]
    return [
        SyntheticSpec("reach", 120, 0.002),
        SyntheticSpec("helix", 120, 0.001, speed=0.3),
        SyntheticSpec("helix", 120, 0.002, speed=1.5),
        SyntheticSpec("helix", 1000, 0.0005, duration=2.5, speed=1.0),
        SyntheticSpec("lissajous", 120, 0.002),
        SyntheticSpec("lissajous", 60, 0.003),
        SyntheticSpec("polygon", 120, 0.002, speed=0.4),
        SyntheticSpec("wander", 120, 0.002),
        SyntheticSpec("reach", 120, 0.002, spikes=8),
        SyntheticSpec("lissajous", 120, 0.002, dropouts=5),
        SyntheticSpec("helix", 120, 0.002, speed=0.8, time_jitter=0.2),
    ]


# ----------------------------------------------------------------- real recordings
# Read with the project's recording adapters (adapters.recordings), as `mlsstream run`
# and `replay` read them.


def shared_data_dir() -> Path:
    """The ../shared/data folder beside the project root, or ``$MLSSTREAM_SHARED_DATA``.

    Same rule as tests/conftest.py.
    """
    env = os.environ.get("MLSSTREAM_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def _one_track(samples) -> tuple[FloatArray, FloatArray]:
    """Times (s) and positions (m) of a recording holding one tracker."""
    from adapters.recordings import split_tracks

    (track,) = split_tracks(samples).values()
    return track.times, track.points


def _read_tum(path: Path) -> tuple[FloatArray, FloatArray]:
    from adapters.recordings import iter_tum

    return _one_track(iter_tum(path))


def _read_quest_head(path: Path) -> tuple[FloatArray, FloatArray]:
    from adapters.recordings import iter_csv

    head = ("HeadPosX", "HeadPosY", "HeadPosZ")
    return _one_track(iter_csv(path, time_column="time", position_columns=head))


def _read_c3d(path: Path) -> tuple[float, list[str], FloatArray]:
    """(rate, labels, points (frames, markers, 3) metres with NaN where occluded).

    The rate is the frame interval's inverse, to a microhertz (C3D stores it as a
    float; the reader yields times).
    """
    from adapters.recordings import iter_c3d, split_tracks

    tracks = split_tracks(iter_c3d(path))
    labels = list(tracks)
    rate = round(1.0 / float(np.median(np.diff(tracks[labels[0]].times))), 6)
    return rate, labels, np.stack([tracks[label].points for label in labels], axis=1)


def _still_from_truth(
    t: FloatArray, truth: FloatArray, *, speed: float = 0.01, min_length: float = 1.0
) -> tuple[BoolArray, BoolArray]:
    """Still (speed below ``speed`` m/s for ``min_length`` s, margins cut) and moving masks."""
    from mlsstream.metrics import _runs

    v = np.linalg.norm(np.gradient(truth, t, axis=0), axis=1)
    k = max(1, int(0.1 / float(np.median(np.diff(t)))))
    v = np.convolve(v, np.ones(k) / k, mode="same")
    slow = v < speed
    still = np.zeros(len(t), dtype=bool)
    for a, b in _runs(slow):
        if t[b - 1] - t[a] >= min_length:
            still |= (t >= t[a] + STILL_MARGIN) & (t <= t[b - 1] - STILL_MARGIN)
    return still, ~slow


def _real_case(name, description, t, truth, sigma, rate, rng, gap=None, tags=(), source=""):
    t = t - t[0]
    keep = np.r_[True, np.diff(t) > 0]  # drop duplicate stamps
    t, truth = t[keep], truth[keep]
    gap = np.zeros(len(t), dtype=bool) if gap is None else gap[keep]
    noisy = truth + rng.normal(0.0, sigma, truth.shape)
    noisy[gap] = np.nan
    still, moving = _still_from_truth(t, truth)
    return Case(
        name=name,
        description=description,
        kind="real",
        times=t,
        truth=truth,
        noisy=noisy,
        sigma=sigma,
        rate=rate,
        still=still & ~gap,
        moving=moving,
        gap=gap,
        tags=frozenset(tags),
        source=source,
    )


def real_cases(quick: bool = False, data_dir: Path | None = None) -> list[Case]:
    """Cases built from ../shared/data recordings (empty when the folder is absent)."""
    root = shared_data_dir() if data_dir is None else data_dir
    rng = np.random.default_rng(2026)
    out: list[Case] = []
    seconds = 8.0 if quick else 10.0
    tum = root / "tum_rgbd" / "freiburg1_xyz-groundtruth.txt"
    if tum.is_file():
        t, p = _read_tum(tum)
        sel = t - t[0] <= seconds
        out.append(
            _real_case(
                "tum-fr1xyz-100hz-1mm",
                f"TUM RGB-D fr1_xyz handheld Kinect (mocap truth), first "
                f"{seconds:g} s, 100 Hz, +1 mm noise",
                t[sel],
                p[sel],
                0.001,
                100.0,
                rng,
                source=str(tum.relative_to(root.parent)),
            )
        )
    quest = root / "questset" / "sample_movement_data.csv"
    if quest.is_file() and not quick:
        t, p = _read_quest_head(quest)
        sel = (t >= 10.0) & (t <= 10.0 + seconds)
        out.append(
            _real_case(
                "quest-head-60hz-1mm",
                f"Quest headset pose, real irregular timing (8.9-24.6 ms "
                f"steps), {seconds:g} s, +1 mm noise",
                t[sel],
                p[sel],
                0.001,
                60.0,
                rng,
                tags=("time-jitter",),
                source=str(quest.relative_to(root.parent)),
            )
        )
    c3d = root / "ktk_optitrack" / "kinematics_basket_sprint.c3d"
    if c3d.is_file() and not quick:
        case = _marker_with_real_gaps(c3d, seconds, rng, root)
        if case is not None:
            out.append(case)
    return out


def _marker_with_real_gaps(path: Path, seconds: float, rng, root: Path) -> Case | None:
    """Truth: the marker with the longest gap-free run; gaps: another marker's occlusions.

    Gaps are taken from the marker whose missing fraction over the same frames
    is closest to 15 % with no gap longer than 0.6 s, so the gap pattern is
    real while the truth inside the gaps is known.
    """
    try:
        rate, labels, pts = _read_c3d(path)
    except ImportError:
        return None
    from mlsstream.metrics import _runs

    ok = np.all(np.isfinite(pts), axis=2)  # (frames, markers)
    best = (0, 0, 0)
    for m in range(pts.shape[1]):
        for a, b in _runs(ok[:, m]):
            if b - a > best[0]:
                best = (b - a, m, a)
    length, marker, first = best
    frames = min(length, int(seconds * rate))
    if frames < rate * 2:
        return None
    sl = slice(first, first + frames)
    edge = int(0.25 * rate)  # keep the first and last 0.25 s present
    choice, score = None, np.inf
    for m in range(pts.shape[1]):
        miss = ~ok[sl, m]
        miss[:edge] = miss[-edge:] = False
        runs = _runs(miss)
        if not runs or max(b - a for a, b in runs) > 0.6 * rate:
            continue
        s = abs(miss.mean() - 0.15)
        if s < score:
            choice, score = m, s
    if choice is None:
        return None
    gap = ~ok[sl, choice]
    gap[:edge] = gap[-edge:] = False
    t = np.arange(frames) / rate
    return _real_case(
        "optitrack-sprint-120hz-0.5mm-realgaps",
        f"OptiTrack wheelchair sprint, marker {labels[marker]} ({frames / rate:.1f} s, 120 Hz, "
        f"+0.5 mm noise) with the real occlusion pattern of {labels[choice]} "
        f"({gap.mean() * 100:.0f} % missing)",
        t,
        pts[sl, marker],
        0.0005,
        rate,
        rng,
        gap=gap,
        tags=("gap", "real-gaps"),
        source=str(path.relative_to(root.parent)),
    )


#: Amplitude of the spike-probe's single spike (:func:`spike_probe`), metres.
SPIKE_PROBE_AMPLITUDE = 0.05


def spike_probe(
    case: Case, *, amplitude: float = SPIKE_PROBE_AMPLITUDE, seed: int = 7
) -> tuple[FloatArray, int]:
    """The case's input with one extra spike of ``amplitude`` metres at a moving sample.

    Returns ``(spiked_input, index)``; the index is the moving sample nearest
    the middle of the record after its lead-in that carries no other impairment.
    """
    rng = np.random.default_rng(seed)
    ok = case.moving & ~case.gap & ~case.spike_mask
    cand = np.nonzero(ok)[0]
    middle = case.lead_in + (case.n - case.lead_in) // 2
    idx = int(cand[np.argmin(np.abs(cand - middle))])
    return add_spikes(case.noisy, np.array([idx]), amplitude, rng), idx


#: Seeds of the corner cases' repeats (:func:`corner_seed_cases`) besides the case's own
#: (seed 0).  The corner error is a maximum over a few corners: at one seed a corner
#: the detector misses, or a lucky draw, decides it (over seeds 0-9 the offline figure
#: ranged from 1.8 to 4.6 mm before local.SUSPECTED_CORNER, 1.8 to 4.1 mm with it, the
#: Kalman RTS smoother's from 2.3 to 4.0 mm).
CORNER_SEEDS = (1, 2, 3, 4)
#: The same in a ``--quick`` run.
QUICK_CORNER_SEEDS = (1, 2)


def corner_seed_cases(run: Sequence[Case], quick: bool = False) -> list[Case]:
    """The synthetic corner cases of a run again, with other noise and corners.

    Every case of ``run`` made from a recipe (:attr:`Case.spec`) and tagged ``"corner"``
    is made again at each seed of :data:`CORNER_SEEDS` (``quick``:
    :data:`QUICK_CORNER_SEEDS`) other than its own, named ``"<case> seed <k>"``.
    """
    out = []
    for case in run:
        if case.spec is None or "corner" not in case.tags:
            continue
        for seed in QUICK_CORNER_SEEDS if quick else CORNER_SEEDS:
            if seed != case.spec.seed:
                again = make_synthetic(replace(case.spec, seed=seed))
                out.append(replace(again, name=f"{again.name} seed {seed}"))
    return out


def build_cases(
    quick: bool = False, *, real: bool = True, select: Callable[[str], bool] | None = None
) -> list[Case]:
    """All cases of a run: synthetic, then real when ../shared/data is present."""
    cases = [make_synthetic(s) for s in synthetic_specs(quick)]
    if real:
        cases += real_cases(quick)
    if select is not None:
        cases = [c for c in cases if select(c.name)]
    return cases
