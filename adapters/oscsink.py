"""OSC sink: smoothed positions as Open Sound Control messages, VRChat tracker convention.

URL format
    ``osc://HOST:PORT?axes=x,z,y&trackers=left:1,right:2&double=0``
    (default ``127.0.0.1:9000``, VRChat's input port).

    ``axes``     how the output X, Y, Z are made from the sample's x, y, z: a
                 signed permutation such as ``x,z,y`` (the default: a z-up
                 right-handed frame such as ENU to Unity's y-up left-handed
                 world) or ``x,y,-z`` (a y-up right-handed mocap frame to Unity).
    ``trackers`` tracker id -> slot (``1`` .. ``8`` or ``head``), each tracker
                 id and each slot named at most once.  Without it, ids ``1`` ..
                 ``8`` and ``head`` keep their own slot and other ids take the
                 free slots from 8 downwards; samples of trackers beyond
                 the eighth are counted in ``unmapped``.
    ``double``   send 64-bit floats (``d``) instead of OSC's usual 32-bit ``f``.

Wire format
    VRChat "OSC Trackers" (docs.vrchat.com/docs/osc-trackers): address
    ``/tracking/trackers/<1..8|head>/position`` with three floats X, Y, Z,
    world-space metres, +Y up.  A batch of samples goes out as one OSC bundle
    (time tag "immediately") of at most :data:`BUNDLE_LIMIT` messages.  Gaps
    (NaN positions) are not sent; they are counted in ``gaps``.  What is not
    sent is reported to the pipeline in ``skipped`` (``gap``, ``unmapped``),
    so the run's summary does not count it as written.

Required extra
    ``osc`` (python-osc).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence

from mlsstream.errors import AdapterUnavailableError, ConfigError
from mlsstream.sample import Sample
from mlsstream.sinks import split_host_port
from mlsstream.sources import parse_options

ADDRESS = "/tracking/trackers/{slot}/position"
SLOTS = ("1", "2", "3", "4", "5", "6", "7", "8")
#: Messages per bundle: a position message is 52 bytes (56 in a bundle), so 24 keep a
#: bundle at 1.36 kB, inside one Ethernet frame.
BUNDLE_LIMIT = 24


def parse_axes(text: str) -> tuple[tuple[int, float], ...]:
    """Parse a signed axis permutation such as ``x,z,y`` into (index, sign) pairs.

    Examples
    --------
    >>> parse_axes("x,z,y")
    ((0, 1.0), (2, 1.0), (1, 1.0))
    >>> parse_axes("-x,y,z")[0]
    (0, -1.0)
    """
    parts = [p.strip().lower() for p in text.split(",")]
    out = []
    for part in parts:
        sign = -1.0 if part.startswith("-") else 1.0
        name = part.lstrip("+-")
        if name not in ("x", "y", "z"):
            break
        out.append(("xyz".index(name), sign))
    if len(out) != 3 or len(parts) != 3 or sorted(i for i, _ in out) != [0, 1, 2]:
        raise ConfigError(f"osc sink axes must be a signed permutation of x,y,z such as x,z,y, "
                          f"got {text!r}")
    return tuple(out)


def map_axes(position: Sequence[float], axes: Sequence[tuple[int, float]]) -> tuple[float, ...]:
    """Apply a parsed axis mapping to a position (metres)."""
    return tuple(sign * position[index] for index, sign in axes)


def format_osc(sample: Sample, slot: str, axes: Sequence[tuple[int, float]]) -> tuple[str, tuple]:
    """The OSC address and the three float arguments for one sample.

    Examples
    --------
    >>> format_osc(Sample(0.0, (1.0, 2.0, 3.0)), "1", parse_axes("x,z,y"))
    ('/tracking/trackers/1/position', (1.0, 3.0, 2.0))
    """
    return ADDRESS.format(slot=slot), map_axes(sample.position, axes)


def check_tracker_slots(mapping: Mapping[str, str]) -> dict[str, str]:
    """Check a tracker -> slot mapping: every slot ``1`` .. ``8`` or ``head``, each used once.

    Parameters
    ----------
    mapping : mapping of str to str
        Tracker id -> slot.

    Returns
    -------
    dict
        A copy of ``mapping``.

    Raises
    ------
    ConfigError
        A slot is not ``1`` .. ``8`` or ``head``, or two trackers share a slot.

    Examples
    --------
    >>> check_tracker_slots({"left": "1", "hmd": "head"})
    {'left': '1', 'hmd': 'head'}
    """
    owner: dict[str, str] = {}
    for tracker, slot in mapping.items():
        if slot not in (*SLOTS, "head"):
            raise ConfigError(f"osc sink trackers must map each id to a slot 1..8 or head, "
                              f"got {tracker!r} -> {slot!r}")
        if slot in owner:
            raise ConfigError(f"osc sink trackers must use each slot once, got slot {slot} for "
                              f"{owner[slot]!r} and {tracker!r}")
        owner[slot] = tracker
    return dict(mapping)


def parse_tracker_slots(text: str) -> dict[str, str]:
    """Parse ``left:1,right:2,hmd:head`` into a tracker -> slot mapping.

    Each tracker id may appear once and each slot may be used once (see
    :func:`check_tracker_slots`).

    Raises
    ------
    ConfigError
        An item is not ``id:slot``, a tracker id is repeated, or a slot is bad or repeated.
    """
    mapping: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        tracker, sep, slot = item.rpartition(":")
        if not sep or not tracker or slot not in (*SLOTS, "head"):
            raise ConfigError(f"osc sink trackers must look like id:1..8 or id:head, got {item!r}")
        if tracker in mapping:
            raise ConfigError(f"osc sink trackers must name each tracker once, got {tracker!r} "
                              f"twice ({tracker}:{mapping[tracker]} and {item})")
        mapping[tracker] = slot
    return check_tracker_slots(mapping)


class OscSink:
    """Send samples to an OSC receiver (VRChat by default) over UDP.

    Parameters
    ----------
    host, port : str, int
        The receiver; default ``127.0.0.1:9000``.
    axes : str
        Signed axis permutation (see the module docstring), default ``x,z,y``.
    trackers : mapping, optional
        Tracker id -> slot (``"1"`` .. ``"8"``, ``"head"``), each slot used once.
    double : bool
        Send 64-bit floats.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 9000, *, axes: str = "x,z,y",
                 trackers: Mapping[str, str] | None = None, double: bool = False) -> None:
        try:
            from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
            from pythonosc.osc_message_builder import OscMessageBuilder
            from pythonosc.udp_client import UDPClient
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise AdapterUnavailableError("the OSC sink", "osc") from err
        self._bundle = OscBundleBuilder
        self._immediately = IMMEDIATELY
        self._message = OscMessageBuilder
        self.axes = parse_axes(axes)
        self.slots: dict[str, str] = check_tracker_slots(trackers or {})
        self.type_tag = "d" if double else "f"
        self.client = UDPClient(host, port)
        self.sent = 0
        self.gaps = 0
        self.unmapped: Counter[str] = Counter()

    @property
    def skipped(self) -> Counter[str]:
        """Samples taken but not sent, by reason (``gap``, ``unmapped``), for the run's summary."""
        return +Counter({"gap": self.gaps, "unmapped": self.unmapped.total()})

    def slot_of(self, tracker: str) -> str | None:
        """The slot a tracker is sent to (assigned on first sight), or None when all are taken.

        Ids ``1`` .. ``8`` and ``head`` take their own slot; other ids (and a
        numbered id whose slot is taken) take the highest free numbered slot.
        Taken from the top, the slots of ids counted from 1 stay free whichever
        id is seen first: ids ``1`` .. ``n`` and up to ``8 - n`` others all keep
        their slots.
        """
        slot = self.slots.get(tracker)
        if slot is not None:
            return slot
        used = set(self.slots.values())
        if tracker in (*SLOTS, "head") and tracker not in used:
            slot = tracker
        else:
            free = [s for s in reversed(SLOTS) if s not in used]
            if not free:
                return None
            slot = free[0]
        self.slots[tracker] = slot
        return slot

    def _build(self, sample: Sample):
        if not all(math.isfinite(c) for c in sample.position):
            self.gaps += 1
            return None
        slot = self.slot_of(sample.tracker)
        if slot is None:
            self.unmapped[sample.tracker] += 1
            return None
        address, values = format_osc(sample, slot, self.axes)
        builder = self._message(address=address)
        for value in values:
            builder.add_arg(float(value), self.type_tag)
        return builder.build()

    def write(self, sample: Sample) -> None:
        """Send one message."""
        message = self._build(sample)
        if message is not None:
            self.client.send(message)
            self.sent += 1

    def write_many(self, samples: Sequence[Sample]) -> None:
        """Send a batch as bundles of at most :data:`BUNDLE_LIMIT` messages.

        A send that fails raises with ``written``: the samples of the earlier bundles, which
        went out (the run counts only the rest as failed).
        """
        messages = [m for m in (self._build(s) for s in samples) if m is not None]
        for start in range(0, len(messages), BUNDLE_LIMIT):
            bundle = self._bundle(self._immediately)
            for message in messages[start:start + BUNDLE_LIMIT]:
                bundle.add_content(message)
            try:
                self.client.send(bundle.build())
            except Exception as err:
                self.sent += start
                err.written = start  # type: ignore[attr-defined]
                raise
        self.sent += len(messages)

    def close(self) -> None:
        """Close the UDP socket."""
        sock = getattr(self.client, "_sock", None)
        if sock is not None:
            sock.close()


def open_url(spec: str) -> OscSink:
    """Open ``osc://HOST:PORT?axes=x,z,y&trackers=a:1,b:2&double=0``."""
    where, options = parse_options(spec, {"axes": str, "trackers": str, "double": bool},
                                   what="osc sink")
    host, port = split_host_port(where, 9000, what="osc sink", url=f"osc:{where}")
    return OscSink(host, port, axes=options.get("axes", "x,z,y"),
                   trackers=parse_tracker_slots(options.get("trackers", "")),
                   double=options.get("double", False))
