"""LSL sink: smoothed positions as Lab Streaming Layer MoCap streams, one outlet per tracker.

URL format
    ``lsl:NAME?rate=120&format=float32&unit=meters``

    ``NAME``   stream name prefix (default ``mlsstream``); tracker ``T`` is
               published as stream ``NAME T`` with source id ``mlsstream:NAME:T``.
    ``rate``   nominal sampling rate in Hz (default 0: irregular).
    ``format`` ``float32`` (default) or ``double64`` (for large coordinates).
    ``unit``   ``meters`` (default) or ``millimeters``; values are scaled to match.

Wire format
    XDF MoCap convention, as the Qualisys, Kinect and OptiTrack LSL apps use:
    stream type ``MoCap``, three channels per stream, each described under
    ``desc/channels/channel`` with ``label`` (``T_X`` ...), ``marker`` (the
    tracker id), ``type`` (``PositionX``/``Y``/``Z``) and ``unit``.  Gaps are
    pushed as NaN.  Each sample is pushed with a timestamp in ``local_clock()``
    terms: the source time plus its tracker's offset, the difference between
    ``local_clock()`` and the source time of that tracker's first sample.
    Each tracker gets its own offset because trackers may run on unrelated
    clocks (MAVLink's ``local`` tracker counts milliseconds since boot, its
    ``mocap`` tracker Unix microseconds).  Intervals between a tracker's
    samples are the source's; the offset includes the pipeline's delay and
    any smoother lag, constant over the run.

Required extra
    ``lsl`` (pylsl with its bundled liblsl).  Discovery is multicast at site
    scope by default; tests point ``LSL_APICFG`` at a file with
    ``[multicast] ResolveScope = machine`` (see protocols.md 5.1).
"""

from __future__ import annotations

from collections.abc import Sequence

from mlsstream.errors import AdapterUnavailableError, ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import parse_options

UNITS = {"meters": 1.0, "millimeters": 1000.0}
FORMATS = ("float32", "double64")


def channel_labels(tracker: str) -> list[str]:
    """Channel labels of one tracker's stream.

    Examples
    --------
    >>> channel_labels("wand")
    ['wand_X', 'wand_Y', 'wand_Z']
    """
    return [f"{tracker}_{axis}" for axis in "XYZ"]


class LslSink:
    """Publish samples as LSL MoCap streams, one outlet per tracker (created on first sight).

    Parameters
    ----------
    name : str
        Stream name prefix.
    rate : float
        Nominal rate in Hz, 0 for irregular.
    format : {"float32", "double64"}
        Channel format.
    unit : {"meters", "millimeters"}
        Unit written in the metadata; positions are scaled to it.
    """

    def __init__(self, name: str = "mlsstream", *, rate: float = 0.0, format: str = "float32",
                 unit: str = "meters") -> None:
        try:
            import pylsl
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise AdapterUnavailableError("the LSL sink", "lsl") from err
        if format not in FORMATS:
            raise ConfigError(f"lsl sink format must be float32 or double64, got {format!r}")
        if unit not in UNITS:
            raise ConfigError(f"lsl sink unit must be meters or millimeters, got {unit!r}")
        if not rate >= 0:
            raise ConfigError(f"lsl sink rate must be >= 0 Hz, got {rate}")
        self.pylsl = pylsl
        self.name = name
        self.rate = rate
        self.format = format
        self.unit = unit
        self.scale = UNITS[unit]
        self.outlets: dict[str, object] = {}
        #: Tracker -> ``local_clock()`` minus source time, set by its first sample.
        self.offsets: dict[str, float] = {}

    def stream_info(self, tracker: str):
        """The ``StreamInfo`` (with channel metadata) of one tracker's stream."""
        pylsl = self.pylsl
        channel_format = pylsl.cf_float32 if self.format == "float32" else pylsl.cf_double64
        info = pylsl.StreamInfo(f"{self.name} {tracker}", "MoCap", 3, self.rate, channel_format,
                                f"mlsstream:{self.name}:{tracker}")
        channels = info.desc().append_child("channels")
        for label, axis in zip(channel_labels(tracker), "XYZ", strict=True):
            channel = channels.append_child("channel")
            channel.append_child_value("label", label)
            channel.append_child_value("marker", tracker)
            channel.append_child_value("type", f"Position{axis}")
            channel.append_child_value("unit", self.unit)
        info.desc().append_child_value("manufacturer", "mlsstream")
        return info

    def _outlet(self, tracker: str):
        outlet = self.outlets.get(tracker)
        if outlet is None:
            outlet = self.pylsl.StreamOutlet(self.stream_info(tracker))
            self.outlets[tracker] = outlet
        return outlet

    def write(self, sample: Sample) -> None:
        """Push one sample to its tracker's outlet, stamped on the LSL clock.

        The tracker's first sample sets its offset to ``local_clock()`` (see
        the module docstring); later samples keep their source intervals.
        """
        offset = self.offsets.get(sample.tracker)
        if offset is None:
            offset = self.offsets[sample.tracker] = self.pylsl.local_clock() - sample.t
        values = [c * self.scale for c in sample.position]
        self._outlet(sample.tracker).push_sample(values, sample.t + offset)

    def write_many(self, samples: Sequence[Sample]) -> None:
        """Push a batch (one ``push_sample`` each; outlets buffer internally).

        A push that fails raises with ``written``: the samples pushed before it.
        """
        for index, sample in enumerate(samples):
            try:
                self.write(sample)
            except Exception as err:
                err.written = index  # type: ignore[attr-defined]
                raise

    def close(self) -> None:
        """Destroy the outlets."""
        self.outlets.clear()


def open_url(spec: str) -> LslSink:
    """Open ``lsl:NAME?rate=0&format=float32&unit=meters``."""
    name, options = parse_options(spec, {"rate": float, "format": str, "unit": str},
                                  what="lsl sink")
    return LslSink(name or "mlsstream", rate=options.get("rate", 0.0),
                   format=options.get("format", "float32"), unit=options.get("unit", "meters"))
