"""Mapping config, DBC loading and the pure SampleAssembler (no bus)."""

from __future__ import annotations

import math
import struct

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can

from adapters.canmap import (
    SampleAssembler,
    encode_sample,
    load_dbc,
    load_mapping,
    mapping_from_dict,
    raw_mapping,
)
from mlsstream.errors import ConfigError, InputError
from mlsstream.sample import Sample
from tests.canfixtures import (
    EXTENDED_Z_DBC,
    EXTENDED_Z_MAP,
    MAPS,
    TRACKER_DBC,
    helix,
    write_mapping_files,
    write_tracker_files,
)


def frames_for(mapping, points, *, spacing=0.0002, first_counter=0):
    """Encode points as a device would: parts ``spacing`` s apart, counters increasing."""
    out = []
    for i, (t, p) in enumerate(points):
        for k, f in enumerate(encode_sample(mapping, Sample(t, p), counter=first_counter + i)):
            f.timestamp = t + k * spacing
            out.append(f)
    return out


def quantum(layout):
    return {"split": 1e-4, "counted": 1e-3, "mux": 1e-3, "fd": 1e-6}[layout]


@pytest.mark.parametrize("layout", sorted(MAPS))
def test_round_trip_every_layout(tmp_path, layout):
    dbc, toml = write_tracker_files(tmp_path, layout)
    mapping = load_mapping(toml, dbc)
    points = helix(60)
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames_for(mapping, points))
    assert len(samples) == len(points)
    for s, (t, p) in zip(samples, points, strict=True):
        assert s.t == pytest.approx(t, abs=1e-6)
        assert s.position == pytest.approx(p, abs=quantum(layout) / 2 + 1e-9)
    assert asm.frames.rejected == {}
    assert asm.frames.good == asm.frames.received == len(points) * len(mapping.parts)
    assert asm.samples.emitted == len(points)
    assert asm.samples.incomplete == 0


def test_mapping_file_may_name_its_dbc(tmp_path):
    write_tracker_files(tmp_path, "fd")
    toml = tmp_path / "own.toml"
    toml.write_text('dbc = "tracker.dbc"\n' + MAPS["fd"])
    mapping = load_mapping(toml)
    assert mapping.parts[0].message == "TRK_POS_FD"
    assert mapping.message(787).is_fd


def test_mux_value_taken_from_dbc_when_omitted(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "mux")
    mapping = load_mapping(toml, dbc)
    assert sorted(p.mux for p in mapping.parts) == [0, 1, 2]  # z gave no mux: DBC says m2


MIXED_MUX_DBC = """VERSION ""
NS_ :
BS_:
BU_: TRK HOST
BO_ 800 POS: 8 TRK
 SG_ Sel M : 0|8@1+ (1,0) [0|1] "" HOST
 SG_ X : 8|16@1- (0.001,0) [-32.768|32.767] "m" HOST
 SG_ Y m0 : 24|16@1- (0.001,0) [-32.768|32.767] "m" HOST
 SG_ Z m1 : 24|16@1- (0.001,0) [-32.768|32.767] "m" HOST
"""


def test_axes_on_plain_and_multiplexed_signals_of_one_message_are_refused(tmp_path):
    """x on a plain signal, y and z behind the multiplexer of the same message: every frame
    would feed the plain part and no sample would ever complete (all `incomplete`), so the
    mapping is refused at load, naming the message and the axes."""
    dbc = tmp_path / "mixed.dbc"
    dbc.write_text(MIXED_MUX_DBC)
    cfg = {a: {"message": "POS", "signal": a.upper()} for a in "xyz"}
    with pytest.raises(ConfigError, match=r"'POS' has axes x on plain signals and y, z behind"):
        mapping_from_dict(cfg, load_dbc(dbc))


def _fd_mapping(tmp_path, **timestamp):
    dbc, _toml = write_tracker_files(tmp_path, "fd")
    cfg = {a: {"message": "TRK_POS_FD", "signal": a.upper()} for a in "xyz"}
    cfg["timestamp"] = {"message": "TRK_POS_FD", "signal": "TimeUs", **timestamp}
    return mapping_from_dict(cfg, load_dbc(dbc))


def _fd_frame(us, t_frame):
    return can.Message(
        arbitration_id=787, is_extended_id=False, is_fd=True, timestamp=t_frame,
        data=struct.pack("<fffI", 0.1, 0.2, 1.0, us % 2**32),
    )  # fmt: skip


def test_the_timestamp_signal_is_converted_by_its_dbc_unit(tmp_path):
    """TimeUs is in "us": without a scale the device times are seconds (they were taken
    as seconds a million times too large), a scale that contradicts the unit is refused."""
    mapping = _fd_mapping(tmp_path)
    assert mapping.parts[0].timestamp_scale == 1e-6
    asm = SampleAssembler(mapping)
    times = [asm.feed(_fd_frame(us, 0.0)).t for us in (1_000_000, 1_010_000, 1_020_000)]
    assert times == pytest.approx([1.0, 1.01, 1.02])
    assert _fd_mapping(tmp_path, scale=1e-6).parts[0].timestamp_scale == 1e-6
    with pytest.raises(ConfigError, match=r"timestamp\.scale = 0\.001 s per unit contradicts"):
        _fd_mapping(tmp_path, scale=1e-3)


@pytest.mark.parametrize("frame_times", [True, False])
def test_a_wrapping_microsecond_counter_keeps_the_times_increasing(tmp_path, frame_times):
    """The uint32 microsecond counter wraps after 4294.967 s (71.6 min of device uptime):
    the times run on across the wrap, judged by the frames' times when they have them,
    else by the fall of about a period; every later sample was non_increasing_time."""
    asm = SampleAssembler(_fd_mapping(tmp_path))
    start = 2**32 - 100_000
    out = [
        asm.feed(_fd_frame(start + i * 10_000, 1000.0 + 0.01 * i if frame_times else 0.0))
        for i in range(20)
    ]
    assert [s.t for s in out] == pytest.approx([(start + i * 10_000) * 1e-6 for i in range(20)])
    assert asm.samples.rejected == {}


def test_a_rebooted_device_clock_is_rebased_not_taken_for_a_wrap(tmp_path):
    """At 3000 s of uptime (past half the counter's period) the device reboots and its clock
    starts again 5 s later: the frames' times say it is no wrap; one sample is lost and the
    next ones follow the last by the time the device was away, as with the serial trackers."""
    asm = SampleAssembler(_fd_mapping(tmp_path))
    before = [asm.feed(_fd_frame(3_000_000_000 + i * 10_000, 50.0 + 0.01 * i)) for i in range(3)]
    after = [asm.feed(_fd_frame(500_000 + i * 10_000, 55.02 + 0.01 * i)) for i in range(4)]
    assert [s.t for s in before] == pytest.approx([3000.0, 3000.01, 3000.02])
    assert after[0] is None
    assert [s.t for s in after[1:]] == pytest.approx([3005.03, 3005.04, 3005.05], abs=1e-6)
    assert asm.samples.rejected == {"non_increasing_time": 1}


def test_encoded_bytes_match_protocols_doc(tmp_path):
    """The byte examples of protocols.md 4.11, through our encoder."""
    dbc, _toml = write_tracker_files(tmp_path, "split")
    db = load_dbc(dbc)
    xy = db.get_message_by_name("TRK_POS_XY")
    assert xy.encode({"PosX": 1.2345, "PosY": -0.5}).hex(" ") == "39 30 00 00 78 ec ff ff"
    mux = mapping_from_dict(
        {
            "x": {"message": "TRK_POS_MUX", "signal": "PosX"},
            "y": {"message": "TRK_POS_MUX", "signal": "PosY"},
            "z": {"message": "TRK_POS_MUX", "signal": "PosZ"},
        },
        db,
    )
    frames = encode_sample(mux, Sample(0.0, (0.0, 2.5, 0.0)))
    assert frames[1].data.hex(" ") == "01 c4 09 00 00 00 00 00"


def test_orphan_value_tables_load_without_editing_the_file(tmp_path, caplog):
    dbc, toml = write_tracker_files(tmp_path, "split", orphans=True)
    before = dbc.read_bytes()
    import cantools

    with pytest.raises(cantools.database.UnsupportedDatabaseFormatError):
        cantools.database.load_file(str(dbc), strict=False)  # the cantools strictness
    db = load_dbc(dbc)
    assert dbc.read_bytes() == before
    assert "ignored 3 VAL_/SIG_VALTYPE_ lines" in caplog.text
    # the defined value table survives; the orphans are gone
    z = db.get_message_by_name("TRK_POS_Z")
    assert z.get_signal_by_name("Counter").choices[0] == "start"
    assert load_mapping(toml, dbc).frame_ids == {784, 785}


@pytest.mark.parametrize(
    ("cfg", "fragment"),
    [
        ({"x": {"message": "TRK_POS_XY", "signal": "PosQ"}}, "signal 'PosQ' not found in message"),
        ({"x": {"message": "NOPE", "signal": "PosX"}}, "no message named 'NOPE'"),
        ({"x": {"message": 4000, "signal": "PosX"}}, "no message with frame id 4000"),
        ({"x": {"message": "TRK_POS_MUX", "signal": "PosX", "mux": 1}}, "mux must be one of [0]"),
        ({"x": {"message": "TRK_POS_XY", "signal": "PosX", "mux": 1}}, "is not multiplexed"),
        ({"x": {"message": "TRK_POS_XY", "signal": "PosX", "gain": 2}}, "unknown key(s) ['gain']"),
        ({"scale_to_m": 0}, "scale_to_m must be positive"),
        ({"window": -1}, "window must be positive"),
        ({"speed": 1}, "unknown key(s) ['speed']"),
        ({"counter": {"message": "TRK_POS_FD", "signal": "TimeUs"}}, "carries no mapped axis"),
    ],
)
def test_bad_mapping_is_one_clear_config_error(tmp_path, cfg, fragment):
    db = load_dbc(write_tracker_files(tmp_path, "split")[0])
    base = {
        "x": {"message": "TRK_POS_XY", "signal": "PosX"},
        "y": {"message": "TRK_POS_XY", "signal": "PosY"},
        "z": {"message": "TRK_POS_Z", "signal": "PosZ"},
    }
    with pytest.raises(ConfigError) as err:
        mapping_from_dict({**base, **cfg}, db)
    assert fragment in str(err.value)


def test_missing_axis_and_missing_files(tmp_path):
    db = load_dbc(write_tracker_files(tmp_path, "split")[0])
    with pytest.raises(ConfigError, match="missing axis 'z'"):
        mapping_from_dict(
            {
                "x": {"message": "TRK_POS_XY", "signal": "PosX"},
                "y": {"message": "TRK_POS_XY", "signal": "PosY"},
            },
            db,
        )
    with pytest.raises(InputError, match="DBC file not found"):
        load_dbc(tmp_path / "absent.dbc")
    with pytest.raises(ConfigError, match="no DBC given"):
        load_mapping(tmp_path / "split.toml")


def test_duplicate_message_names_need_a_frame_id(tmp_path):
    text = TRACKER_DBC.replace("BO_ 789 TRK_POS_ZC", "BO_ 789 TRK_POS_Z")
    (tmp_path / "dup.dbc").write_text(text)
    db = load_dbc(tmp_path / "dup.dbc")
    cfg = {
        "x": {"message": "TRK_POS_XY", "signal": "PosX"},
        "y": {"message": "TRK_POS_XY", "signal": "PosY"},
        "z": {"message": "TRK_POS_Z", "signal": "PosZ"},
    }
    with pytest.raises(ConfigError, match=r"names several messages \(frame ids 785, 789\)"):
        mapping_from_dict(cfg, db)
    cfg["z"]["message"] = "0x311"
    assert mapping_from_dict(cfg, db).frame_ids == {784, 785}


def test_extended_id_at_or_below_0x7ff_is_kept_apart_from_the_standard_id(tmp_path):
    """Extended 0x311 next to standard 0x311: mapped by name it decodes, and only from
    extended frames (cantools' lookup needs force_extended_id for ids <= 0x7FF)."""
    dbc, toml = write_mapping_files(tmp_path, EXTENDED_Z_DBC, EXTENDED_Z_MAP)
    mapping = load_mapping(toml, dbc)
    asm = SampleAssembler(mapping)
    points = helix(5)
    frames = frames_for(mapping, points, spacing=0.001)
    assert [f.is_extended_id for f in frames[:2]] == [False, True]
    standard_z = can.Message(
        timestamp=frames[1].timestamp,
        arbitration_id=0x311,
        is_extended_id=False,
        data=bytes(frames[1].data),
    )  # the standard TRK_POS_Z: not mapped here
    samples = asm.feed_all([*frames[:1], standard_z, *frames[1:]])
    assert len(samples) == len(points)
    for s, (_, p) in zip(samples, points, strict=True):
        assert s.position == pytest.approx(p, abs=1e-4)
    assert asm.frames.rejected == {"unknown_id": 1}
    assert mapping.frame_keys == {(0x310, False), (0x311, True)}
    assert mapping.can_filters() == [
        {"can_id": 0x310, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x311, "can_mask": 0x1FFFFFFF, "extended": True},
    ]


def test_extended_message_by_frame_id(tmp_path):
    db = load_dbc(write_mapping_files(tmp_path, EXTENDED_Z_DBC, EXTENDED_Z_MAP)[0])
    xy = {
        "x": {"message": "TRK_POS_XY", "signal": "PosX"},
        "y": {"message": "TRK_POS_XY", "signal": "PosY"},
    }
    # the plain number names both: one line saying how to choose
    with pytest.raises(ConfigError, match="names a standard and an extended message"):
        mapping_from_dict({**xy, "z": {"message": 785, "signal": "PosZ"}}, db)
    # the DBC notation (bit 31 set) names the extended message
    for ref in (2147484433, "0x80000311"):
        mapping = mapping_from_dict({**xy, "z": {"message": ref, "signal": "PosZ"}}, db)
        assert mapping.frame_keys == {(0x310, False), (0x311, True)}
    # ... and with only the extended message in the DBC, the plain number finds it
    only_ext = TRACKER_DBC.replace("BO_ 785 TRK_POS_Z:", "BO_ 2147484433 TRK_POS_Z:")
    db = load_dbc(write_mapping_files(tmp_path, only_ext, "")[0])
    mapping = mapping_from_dict({**xy, "z": {"message": 785, "signal": "PosZ"}}, db)
    assert mapping.frame_keys == {(0x310, False), (0x311, True)}
    with pytest.raises(ConfigError, match="no message with extended frame id 784"):
        mapping_from_dict({**xy, "z": {"message": 0x80000310, "signal": "PosZ"}}, db)


#: x, y in millimetres, z in feet, w with a unit that is not a length.
UNITS_DBC = """VERSION ""
NS_ :
BS_:
BU_: TRK HOST
BO_ 784 TRK_POS_XY: 8 TRK
 SG_ PosX : 0|32@1- (0.1,0) [-214748364.8|214748364.7] "mm" HOST
 SG_ PosY : 32|32@1- (0.1,0) [-214748364.8|214748364.7] "MM" HOST
BO_ 785 TRK_POS_ZW: 8 TRK
 SG_ PosZ : 0|32@1- (0.001,0) [-2147483.648|2147483.647] "ft" HOST
 SG_ PosW : 32|32@1- (1,0) [-2147483648|2147483647] "counts" HOST
"""


def units_mapping(tmp_path, **extra):
    db = load_dbc(write_mapping_files(tmp_path, UNITS_DBC, "")[0])
    cfg = {
        "x": {"message": "TRK_POS_XY", "signal": "PosX"},
        "y": {"message": "TRK_POS_XY", "signal": "PosY"},
        "z": {"message": "TRK_POS_ZW", "signal": "PosZ"},
        **extra,
    }
    return mapping_from_dict(cfg, db)


def test_dbc_length_units_give_the_scale_to_metres(tmp_path):
    mapping = units_mapping(tmp_path)
    frames = mapping.db.get_message_by_name("TRK_POS_XY"), mapping.db.get_message_by_name(
        "TRK_POS_ZW"
    )
    data = [
        frames[0].encode({"PosX": 1000.0, "PosY": -250.0}),
        frames[1].encode({"PosZ": 10.0, "PosW": 0}),
    ]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(
        can.Message(timestamp=1.0 + k * 1e-3, arbitration_id=fid, is_extended_id=False, data=d)
        for k, (fid, d) in enumerate(zip((784, 785), data, strict=True))
    )
    assert [s.position for s in samples] == [pytest.approx((1.0, -0.25, 3.048))]
    # the encoder uses the same factors: metres in, the DBC's units on the wire
    back = encode_sample(mapping, Sample(2.0, (1.0, -0.25, 3.048)))
    assert frames[0].decode(back[0].data) == pytest.approx({"PosX": 1000.0, "PosY": -250.0})
    # a scale that agrees with the unit (either sign) is accepted
    flipped = units_mapping(
        tmp_path, x={"message": "TRK_POS_XY", "signal": "PosX", "scale": -0.001}
    )
    assert [a.scale for p in flipped.parts for a in p.axes] == pytest.approx(
        [-0.001, 0.001, 0.3048]
    )
    # an explicit scale is needed, and used, for a unit that is not a length
    counts = units_mapping(tmp_path, z={"message": "TRK_POS_ZW", "signal": "PosW", "scale": 1e-6})
    assert [a.scale for p in counts.parts for a in p.axes] == pytest.approx([0.001, 0.001, 1e-6])
    # a signal without a unit keeps the old rule: scale * scale_to_m, default metres
    db = load_dbc(write_tracker_files(tmp_path, "mux")[0])
    cfg = {a: {"message": "TRK_POS_Z", "signal": "Counter"} for a in "xyz"}
    assert {a.scale for p in mapping_from_dict(cfg, db).parts for a in p.axes} == {1.0}
    cfg["scale_to_m"] = 0.01
    assert {a.scale for p in mapping_from_dict(cfg, db).parts for a in p.axes} == {0.01}


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        ({"scale_to_m": 1.0}, "can.map.scale_to_m = 1 m per unit contradicts the DBC unit 'mm'"),
        (
            {"y": {"message": "TRK_POS_XY", "signal": "PosY", "scale": 2.0}},
            "can.map.y.scale = 2 m per unit contradicts the DBC unit 'MM' of signal 'PosY'",
        ),
        ({"z": {"message": "TRK_POS_ZW", "signal": "PosW"}}, "has the DBC unit 'counts'"),
    ],
)
def test_scale_contradicting_or_missing_for_the_dbc_unit_is_a_config_error(
    tmp_path, extra, fragment
):
    with pytest.raises(ConfigError) as err:
        units_mapping(tmp_path, **extra)
    assert fragment in str(err.value)


# ------------------------------------------------------------------ raw layouts


def test_raw_int16mm_layout_is_the_documented_struct():
    mapping = raw_mapping("int16mm")
    (frame,) = encode_sample(mapping, Sample(2.0, (1.234, -0.5, 32.767)), counter=300)
    assert frame.arbitration_id == 0x310
    assert not frame.is_extended_id
    assert not frame.is_fd
    assert bytes(frame.data) == struct.pack("<hhhBB", 1234, -500, 32767, 300 % 256, 0)
    # a device writing the struct by hand is decoded to metres
    data = struct.pack("<hhhBB", -32768, 7, 12, 9, 0)
    sample = SampleAssembler(mapping).feed(
        can.Message(timestamp=5.0, arbitration_id=0x310, is_extended_id=False, data=data)
    )
    assert sample.position == pytest.approx((-32.768, 0.007, 0.012))


def test_raw_float32_layout_is_three_le_floats_in_one_fd_frame():
    mapping = raw_mapping("float32", 0x18FF0010)
    (frame,) = encode_sample(mapping, Sample(2.0, (1.5, -2.25, 1e3)))
    assert frame.is_fd
    assert frame.is_extended_id
    assert len(frame.data) == 12
    assert struct.unpack("<fff", bytes(frame.data)) == (1.5, -2.25, 1000.0)
    assert mapping.can_filters() == [
        {"can_id": 0x18FF0010, "can_mask": 0x1FFFFFFF, "extended": True}
    ]


def test_raw_layout_name_is_checked():
    with pytest.raises(ConfigError, match="raw must be one of int16mm, float32"):
        raw_mapping("int12")


# ------------------------------------------------------------------ faults


def test_frame_faults_are_counted_by_reason_and_never_raise(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "mux")
    mapping = load_mapping(toml, dbc)
    good = frames_for(mapping, helix(10))
    x0 = good[0]
    bad = [
        can.Message(timestamp=1.0, arbitration_id=0x123, is_extended_id=False, data=b"\x00" * 8),
        can.Message(timestamp=1.0, arbitration_id=786, is_extended_id=False, data=b"\x00" * 5),
        can.Message(timestamp=1.0, arbitration_id=786, is_extended_id=False, data=b"\x00" * 12),
        can.Message(timestamp=1.0, is_error_frame=True),
        can.Message(
            timestamp=1.0, arbitration_id=786, is_extended_id=False, is_remote_frame=True, dlc=8
        ),
        can.Message(
            timestamp=1.0,
            arbitration_id=786,
            is_extended_id=False,
            data=b"\x03" + bytes(x0.data[1:]),
        ),  # multiplexer value 3 is not in the DBC
    ]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all([*bad, *good])
    assert len(samples) == 10
    assert asm.frames.rejected == {
        "unknown_id": 1,
        "truncated": 1,
        "wrong_dlc": 1,
        "error_frame": 1,
        "remote_frame": 1,
        "decode_error": 1,
    }
    assert asm.frames.received == asm.frames.good + sum(asm.frames.rejected.values()) == 36


def test_multiplexer_value_not_in_the_mapping_is_counted(tmp_path):
    db = load_dbc(write_tracker_files(tmp_path, "mux")[0])
    mapping = mapping_from_dict(
        {
            "x": {"message": "TRK_POS_MUX", "signal": "PosX"},
            "y": {"message": "TRK_POS_MUX", "signal": "PosY"},
            "z": {"message": "TRK_POS_Z", "signal": "PosZ"},
        },
        db,
    )
    full = load_mapping(tmp_path / "mux.toml", tmp_path / "tracker.dbc")
    z_by_mux = [f for f in frames_for(full, helix(3)) if f.data[0] == 2]
    asm = SampleAssembler(mapping)
    assert asm.feed_all(frames_for(mapping, helix(3)) + z_by_mux) != []
    assert asm.frames.rejected == {"unmapped_mux": 3}


def test_counter_skips_and_repeats(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    points = helix(20)
    frames = frames_for(mapping, points, first_counter=250)  # wraps 255 -> 0
    del frames[10:14]  # samples 5 and 6 lost entirely: one gap of 2
    frames.insert(20, frames[19])  # Z part of a sample repeated: counter_repeat
    frames.insert(4, frames[4])  # XY repeated before its Z: counter_repeat too
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames)
    assert len(samples) == 18
    assert asm.frames.rejected == {"counter_repeat": 2}
    assert asm.samples.counter_gaps == 1
    assert asm.samples.lost == 2
    assert asm.samples.incomplete == 0
    assert [s.t for s in samples] == pytest.approx(
        [t for i, (t, _) in enumerate(points) if i not in (5, 6)]
    )


def test_a_single_lost_sample_is_counted(tmp_path):
    """A counter gap of one sample (the commonest loss) is counted, as longer ones are."""
    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    frames = frames_for(mapping, helix(20), first_counter=250)
    del frames[30:32]  # sample 15 lost
    del frames[10:12]  # sample 5 lost
    asm = SampleAssembler(mapping)
    assert len(asm.feed_all(frames)) == 18
    assert (asm.samples.counter_gaps, asm.samples.lost) == (2, 2)


def test_counted_parts_pair_only_on_equal_counters(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    frames = frames_for(mapping, helix(6))
    # drop the Z of sample 1 and the XY of sample 3: their partners are incomplete samples
    frames = [f for i, f in enumerate(frames) if i not in (3, 6)]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames)
    assert len(samples) == 4
    assert asm.samples.incomplete == 2
    # no sample mixes two counters: every position is one of the originals
    originals = [p for _, p in helix(6)]
    for s in samples:
        assert any(
            all(abs(a - b) < 1e-3 for a, b in zip(s.position, p, strict=True)) for p in originals
        )


def test_window_pairing_without_counter_in_every_part(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "split")  # window = 5 ms, counter only in Z
    mapping = load_mapping(toml, dbc)
    assert not mapping.counted
    by_sample = [
        frames_for(mapping, [p], spacing=0.001, first_counter=i) for i, p in enumerate(helix(10))
    ]
    by_sample[2][1].timestamp += 0.007  # Z of sample 2 arrives 8 ms after its XY: too late
    del by_sample[3][0]  # XY of sample 3 lost: Z3 replaces the stale Z2
    by_sample[6].insert(0, by_sample[6][0])  # XY of sample 6 twice before its Z
    asm = SampleAssembler(mapping)
    samples = asm.feed_all([f for fs in by_sample for f in fs])
    assert [round(s.t, 3) for s in samples] == [
        1000.0,
        1000.01,
        *(round(1000 + i / 100, 3) for i in range(4, 10)),
    ]
    # XY2 expired, Z2 replaced by Z3, Z3 expired before XY4, first XY6 replaced by the second
    assert asm.samples.incomplete == 4
    # counters 2 and 3 arrived (in incomplete samples): no counter value went missing
    assert asm.samples.counter_gaps == 0
    assert asm.samples.lost == 0
    assert asm.samples.received == asm.samples.emitted + asm.samples.incomplete == 12
    assert asm.frames.rejected == {}


def test_incomplete_tail_and_non_finite_values():
    mapping = raw_mapping("float32")
    frames = frames_for(mapping, helix(3))
    nan = can.Message(
        timestamp=2000.0,
        arbitration_id=0x313,
        is_extended_id=False,
        is_fd=True,
        data=struct.pack("<fff", 1.0, math.nan, 0.0),
    )
    asm = SampleAssembler(mapping)
    assert len(asm.feed_all([*frames, nan])) == 3
    assert asm.frames.rejected == {"non_finite": 1}


def test_time_must_increase():
    mapping = raw_mapping("int16mm")
    frames = frames_for(mapping, helix(5))
    frames[3].timestamp = frames[1].timestamp
    asm = SampleAssembler(mapping)
    assert len(asm.feed_all(frames)) == 4
    assert asm.samples.non_increasing_time == 1


#: CAN FD x, y, z and a device time T, all float32 (the reviewer's flt.toml).
FLOAT_TIME_DBC = """VERSION ""
NS_ :
    SIG_VALTYPE_
BS_:
BU_: TRK HOST
BO_ 787 TRK_FLT: 16 TRK
 SG_ X : 0|32@1- (1,0) [0|0] "m" HOST
 SG_ Y : 32|32@1- (1,0) [0|0] "m" HOST
 SG_ Z : 64|32@1- (1,0) [0|0] "m" HOST
 SG_ T : 96|32@1- (1,0) [0|0] "s" HOST
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 787 14;
SIG_VALTYPE_ 787 X : 1;
SIG_VALTYPE_ 787 Y : 1;
SIG_VALTYPE_ 787 Z : 1;
SIG_VALTYPE_ 787 T : 1;
"""

FLOAT_TIME_MAP = """[can.map]
x = { message = "TRK_FLT", signal = "X" }
y = { message = "TRK_FLT", signal = "Y" }
z = { message = "TRK_FLT", signal = "Z" }
timestamp = { message = "TRK_FLT", signal = "T" }
"""


def float_time_frame(mapping, t, x=0.1):
    message = mapping.message(787)
    data = message.encode({"X": x, "Y": 0.0, "Z": 0.0, "T": t})
    return can.Message(
        timestamp=0.0, arbitration_id=787, is_extended_id=False, is_fd=True, data=data
    )


def test_non_finite_device_time_is_rejected_and_leaves_the_order_check_alone(tmp_path):
    dbc, toml = write_mapping_files(tmp_path, FLOAT_TIME_DBC, FLOAT_TIME_MAP)
    mapping = load_mapping(toml, dbc)
    asm = SampleAssembler(mapping)
    times = (1.0, 2.0, math.nan, 1.5, 0.5, math.inf, 3.0, -math.inf, 4.0)
    out = [asm.feed(float_time_frame(mapping, t)) for t in times]
    assert [s and s.t for s in out] == [1.0, 2.0, None, None, None, None, 3.0, None, 4.0]
    assert asm.samples.rejected == {"non_finite": 3, "non_increasing_time": 2}
    assert_accounted(asm, [s for s in out if s])


def test_positions_beyond_max_abs_m_are_out_of_range(tmp_path):
    mapping = raw_mapping("float32")

    def frame(t, x):
        return can.Message(
            timestamp=t,
            arbitration_id=0x313,
            is_extended_id=False,
            is_fd=True,
            data=struct.pack("<fff", x, 0.0, 0.0),
        )

    asm = SampleAssembler(mapping)
    xs = [1.0, 3e38, 99_999.0, -1.5e5, 2.0]
    out = [asm.feed(frame(t, x)) for t, x in enumerate(xs)]
    assert [s and s.position[0] for s in out] == [1.0, None, 99_999.0, None, 2.0]
    assert asm.samples.rejected == {"out_of_range": 2}
    assert_accounted(asm, [s for s in out if s])
    assert mapping.max_abs_m == 1e5  # the serial adapters' default
    db = load_dbc(write_mapping_files(tmp_path, FLOAT_TIME_DBC, FLOAT_TIME_MAP)[0])
    axes = {a: {"message": "TRK_FLT", "signal": a.upper()} for a in "xyz"}
    assert mapping_from_dict({**axes, "max_abs_m": 20}, db).max_abs_m == 20.0
    with pytest.raises(ConfigError, match=r"can\.map\.max_abs_m must be positive"):
        mapping_from_dict({**axes, "max_abs_m": -1}, db)


#: One classic frame with int32 latitude and longitude at 1e-7 deg (the reviewer's geo.toml).
GNSS_1E7_DBC = """VERSION ""
NS_ :
BS_:
BU_: GNSS HOST
BO_ 788 GNSS: 8 GNSS
 SG_ Lat : 0|32@1- (1e-07,0) [-90|90] "deg" HOST
 SG_ Lon : 32|32@1- (1e-07,0) [-180|180] "deg" HOST
"""


def test_impossible_fixes_are_out_of_range_and_never_the_origin(tmp_path):
    dbc, toml = write_mapping_files(
        tmp_path,
        GNSS_1E7_DBC,
        '[can.map]\nlat = { message = "GNSS", signal = "Lat" }\n'
        'lon = { message = "GNSS", signal = "Lon" }\n',
    )
    mapping = load_mapping(toml, dbc)
    message = mapping.message(788)
    not_available = 0x7FFFFFFF * 1e-7  # 214.7483647 deg

    def fix(t, lat, lon):
        data = message.encode({"Lat": lat, "Lon": lon}, strict=False)
        return can.Message(timestamp=t, arbitration_id=788, is_extended_id=False, data=data)

    fixes = [
        (1, not_available, not_available),  # first: must not become the origin
        (2, 48.0, 11.0),
        (3, 48.00001, 11.0),
        (4, not_available, 11.0),
        (5, 48.0, not_available),
        (6, 48.00002, 11.0),
    ]
    asm = SampleAssembler(mapping)
    out = [asm.feed(fix(*f)) for f in fixes]
    samples = [s for s in out if s]
    assert [s.t for s in samples] == [2, 3, 6]
    assert samples[0].position == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert samples[2].position[1] == pytest.approx(2.224, abs=0.01)  # metres north, not Mm
    assert asm.samples.rejected == {"out_of_range": 3}
    assert_accounted(asm, samples)
    with pytest.raises(ConfigError, match=r"can\.map\.origin needs"):
        mapping_from_dict(
            {
                "lat": {"message": "GNSS", "signal": "Lat"},
                "lon": {"message": "GNSS", "signal": "Lon"},
                "origin": [214.7, 11.0, 0.0],
            },
            mapping.db,
        )


def assert_accounted(asm, yielded):
    """Both identities, and the records view matches what was yielded."""
    frames, samples, stats = asm.frames, asm.samples, asm.stats
    assert frames.received == frames.good + sum(frames.rejected.values())
    assert samples.received == samples.emitted + sum(samples.rejected.values())
    assert stats.good == samples.emitted == len(yielded)
    assert stats.received == stats.good + sum(stats.rejected.values())
    assert stats.rejected == frames.rejected + samples.rejected


def test_dropped_samples_are_counted_as_samples_and_records(tmp_path):
    """can_run.py: 10 split samples, one Z frame lost, one sample stamped in the past."""
    dbc, toml = write_tracker_files(tmp_path, "split")
    mapping = load_mapping(toml, dbc)
    by_sample = [frames_for(mapping, [p], first_counter=i) for i, p in enumerate(helix(10))]
    del by_sample[4][1]  # the Z frame of sample 4 never arrives
    for f in by_sample[7]:
        f.timestamp -= 1.0  # sample 7 stamped in the past
    asm = SampleAssembler(mapping)
    samples = asm.feed_all([f for fs in by_sample for f in fs])
    assert len(samples) == 8
    assert asm.samples.lost == 0  # sample 4 was assembled (incomplete): not lost as well
    assert asm.samples.rejected == {"incomplete": 1, "non_increasing_time": 1}
    assert asm.samples.received == 10
    assert asm.frames.received == asm.frames.good == 19
    assert asm.stats.rejected == {"incomplete": 1, "non_increasing_time": 1}
    assert asm.stats.received == 10
    assert_accounted(asm, samples)


def test_a_dropped_sample_is_not_also_counted_lost():
    """can_cnt.py: counters 1..5, sample 3 stamped backwards: 4 emitted + 1 rejected = 5."""
    mapping = raw_mapping("int16mm")
    sent = [(1, 1.0), (2, 2.0), (3, 1.5), (4, 4.0), (5, 5.0)]
    frames = [encode_sample(mapping, Sample(t, (0.1, 0.2, 0.3)), counter=c)[0] for c, t in sent]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames)
    assert asm.samples.emitted == 4
    assert asm.samples.non_increasing_time == 1
    assert (asm.samples.counter_gaps, asm.samples.lost) == (0, 0)
    assert asm.samples.received == len(sent)
    assert_accounted(asm, samples)


def test_counter_gaps_count_only_samples_never_assembled(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "split")  # counter in the Z part only
    mapping = load_mapping(toml, dbc)
    by_sample = [
        frames_for(mapping, [p], spacing=0.001, first_counter=i) for i, p in enumerate(helix(12))
    ]
    by_sample[3][1].data = by_sample[3][1].data[:4]  # Z3 truncated: XY3 becomes incomplete
    del by_sample[6:8]  # samples 6 and 7 lost entirely
    asm = SampleAssembler(mapping)
    samples = asm.feed_all([f for fs in by_sample for f in fs])
    assert len(samples) == 9
    # the gap 2 -> 4 is XY3, counted incomplete; only the gap 5 -> 8 is lost
    assert (asm.samples.counter_gaps, asm.samples.lost) == (1, 2)
    assert asm.frames.rejected == {"truncated": 1}
    assert asm.samples.rejected == {"incomplete": 1}
    assert_accounted(asm, samples)


# ------------------------------------------------------------------ geodetic


def test_geodetic_mapping_converts_to_local_enu(tmp_path):
    dbc = tmp_path / "gnss.dbc"
    dbc.write_text("""VERSION ""
NS_ :
BS_:
BU_:
BO_ 19 gnss_pos: 8 Vector__XXX
 SG_ PositionAccuracy : 58|6@1+ (1,0) [0|63] "m" Vector__XXX
 SG_ Latitude : 1|28@1+ (1E-006,-90) [-90|90] "deg" Vector__XXX
 SG_ Longitude : 29|29@1+ (1E-006,-180) [-180|180] "deg" Vector__XXX
 SG_ PositionValid : 0|1@1+ (1,0) [0|1] "" Vector__XXX
BO_ 20 gnss_altitude: 4 Vector__XXX
 SG_ AltitudeValid : 0|1@1+ (1,0) [0|1] "" Vector__XXX
 SG_ Altitude : 1|18@1+ (0.1,-6000) [-6000|20000] "m" Vector__XXX
VAL_ 19 PositionValid 0 "Invalid" 1 "Valid" ;
VAL_ 3 PositionValid 0 "Invalid" 1 "Valid" ;
""")
    toml = tmp_path / "gnss.toml"
    toml.write_text("""[can.map]
lat = { message = "gnss_pos", signal = "Latitude" }
lon = { message = "gnss_pos", signal = "Longitude" }
alt = { message = 20, signal = "Altitude" }
valid = [{ message = 19, signal = "PositionValid" }, { message = 20, signal = "AltitudeValid" }]
window = 0.01
""")
    mapping = load_mapping(toml, dbc)
    db = mapping.db
    pos, alt = db.get_message_by_frame_id(19), db.get_message_by_frame_id(20)

    def fix(t, lat, lon, h, valid=1):
        return [
            can.Message(
                timestamp=t,
                arbitration_id=19,
                is_extended_id=False,
                data=pos.encode(
                    {
                        "Latitude": lat,
                        "Longitude": lon,
                        "PositionValid": valid,
                        "PositionAccuracy": 1,
                    }
                ),
            ),
            can.Message(
                timestamp=t + 0.0003,
                arbitration_id=20,
                is_extended_id=False,
                data=alt.encode({"Altitude": h, "AltitudeValid": 1}),
            ),
        ]

    frames = [
        *fix(1.0, 56.070409, 10.160099, 92.2),
        *fix(2.0, 56.070419, 10.160099, 93.2),
        *fix(3.0, 1.0, 1.0, 0.0, valid=0),
        *fix(4.0, 56.070409, 10.160199, 92.2),
    ]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames)
    assert [s.t for s in samples] == [1.0, 2.0, 4.0]
    assert samples[0].position == pytest.approx((0, 0, 0), abs=1e-6)
    e, n, u = samples[1].position
    assert n == pytest.approx(1.113, abs=0.002)
    assert abs(e) < 1e-3
    assert u == pytest.approx(1.0, abs=1e-3)
    e, n, u = samples[2].position  # 1e-4 deg of longitude at 56 N: N(lat) cos(lat) dlon
    lat = math.radians(56.070409)
    e2 = 1 / 298.257223563 * (2 - 1 / 298.257223563)
    prime_vertical = 6378137.0 / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    # both longitudes are quantised to 1e-6 deg (about 0.06 m here) by the DBC scale
    assert e == pytest.approx(prime_vertical * math.cos(lat) * math.radians(1e-4), abs=0.07)
    assert asm.frames.rejected == {"invalid": 1}
    assert asm.samples.incomplete == 1


def test_geodetic_encode_decode_round_trip():
    import cantools

    db = cantools.database.Database(strict=False)
    db.add_dbc_string("""VERSION ""
NS_ :
BS_:
BU_:
BO_ 1280 GPS_LATLON: 8 Vector__XXX
 SG_ Lat : 7|32@0- (1E-007,0) [-90|90] "deg" Vector__XXX
 SG_ Lon : 39|32@0- (1E-007,0) [-180|180] "deg" Vector__XXX
BO_ 1281 GPS_ALT: 8 Vector__XXX
 SG_ AltCm : 0|32@1- (1,0) [-2147483648|2147483647] "cm" Vector__XXX
 SG_ Seq : 32|8@1+ (1,0) [0|255] "" Vector__XXX
 SG_ Seq2 : 40|8@1+ (1,0) [0|255] "" Vector__XXX
""")  # Motorola (big-endian) lat/lon in 1e-7 deg, altitude in cm
    origin = (41.5749659, -93.7505719, 246.719)
    mapping = mapping_from_dict(
        {
            "lat": {"message": "GPS_LATLON", "signal": "Lat"},
            "lon": {"message": "GPS_LATLON", "signal": "Lon"},
            "alt": {"message": "GPS_ALT", "signal": "AltCm", "scale": 0.01},
            "origin": list(origin),
        },
        db,
    )
    asm = SampleAssembler(mapping)
    enu = [(10.0 * i, -5.0 * i, 0.5 * i) for i in range(5)]
    frames = []
    for i, p in enumerate(enu):
        for k, f in enumerate(encode_sample(mapping, Sample(float(i), p))):
            f.timestamp = i + k * 1e-3
            frames.append(f)
    samples = asm.feed_all(frames)
    assert len(samples) == 5
    for s, p in zip(samples, enu, strict=True):
        # 1e-7 deg is 1.1 cm north, 0.8 cm east here; altitude to 1 cm
        assert s.position == pytest.approx(p, abs=0.012)
    no_origin = mapping_from_dict(
        {
            "lat": {"message": "GPS_LATLON", "signal": "Lat"},
            "lon": {"message": "GPS_LATLON", "signal": "Lon"},
        },
        db,
    )
    with pytest.raises(ConfigError, match="needs origin"):
        encode_sample(no_origin, Sample(0.0, (0.0, 0.0, 0.0)))


@pytest.mark.parametrize(
    "text",
    ["", "not a DBC at all\n", TRACKER_DBC.replace(" SG_ X : 0|32@1- (1,0)", " SG_ X : 0|")],
    ids=["empty", "not-dbc", "signal-cut-short"],
)
def test_a_dbc_that_does_not_parse_is_an_input_error_naming_the_file(tmp_path, text):
    dbc = tmp_path / "broken.dbc"
    dbc.write_text(text, encoding="ascii")
    with pytest.raises(InputError, match=r"broken\.dbc: cannot parse DBC"):
        load_dbc(dbc)


@pytest.mark.parametrize("encoding", ["utf-8", "cp1252"])
def test_a_dbc_in_utf8_or_cp1252_loads_and_keeps_its_micro_unit(tmp_path, encoding):
    """A UTF-8 DBC with a CJK comment stopped the load with UnicodeDecodeError (a byte
    cp1252 leaves undefined), and its "µs" unit was read as "Âµs", not a time unit."""
    text = TRACKER_DBC.replace('"us" HOST', '"µs" HOST')
    if encoding == "utf-8":
        text += 'CM_ SG_ 785 PosZ "高度 位置";\n'
    dbc, toml = write_mapping_files(tmp_path, "", MAPS["fd"].replace(", scale = 1e-6", ""))
    dbc.write_bytes(text.encode(encoding))
    db = load_dbc(dbc)
    assert db.get_message_by_name("TRK_POS_FD").get_signal_by_name("TimeUs").unit == "µs"
    mapping = load_mapping(toml, dbc)
    assert mapping.parts[0].timestamp_scale == 1e-6
    frame = encode_sample(mapping, Sample(12.5, (0.1, 0.2, 0.3)))[0]
    assert SampleAssembler(mapping).feed(frame).t == pytest.approx(12.5)


def test_a_dbc_comment_in_neither_utf8_nor_cp1252_does_not_stop_the_load(tmp_path):
    dbc = tmp_path / "gbk.dbc"
    dbc.write_bytes((TRACKER_DBC + 'CM_ SG_ 785 PosZ "實際高度";\n').encode("gbk"))
    assert load_dbc(dbc).get_message_by_name("TRK_POS_Z").frame_id == 785


def test_a_mapping_file_that_is_not_utf8_is_an_input_error_naming_it(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "split")
    toml.write_bytes(b"# caf\xe9 (latin-1)\n" + toml.read_bytes())
    with pytest.raises(InputError, match=r"split\.toml: not UTF-8 text"):
        load_mapping(toml, dbc)


def test_counted_parts_of_interleaved_samples_are_paired_by_counter(tmp_path, rng):
    """A sample's frames need not all arrive before the next sample's: CAN arbitration sends
    the XY frame (id 788) of sample i+1 before the Z frame (789) of sample i when both wait.
    Matched by counter value, every sample whose frames arrived is emitted (1 in 5 were, the
    rest counted incomplete and counter_repeat); one with a frame lost is incomplete, one
    with both lost is lost.  Reference: count the frames that arrived per sample."""
    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    points = helix(300)
    parts = [frames_for(mapping, [p], first_counter=i) for i, p in enumerate(points)]
    arrived = [[rng.random() > 0.1 for _ in range(2)] for _ in points]
    arrived[-1] = [True, True]  # a loss at the very end is not detectable as lost
    order = []  # XY0, XY1, Z0, XY2, Z1, ...: each Z one sample late
    for i in range(len(points)):
        order.append((i, 0))
        if i:
            order.append((i - 1, 1))
    order.append((len(points) - 1, 1))
    frames = [parts[i][k] for i, k in order if arrived[i][k]]
    asm = SampleAssembler(mapping)
    samples = asm.feed_all(frames)
    complete = [i for i, a in enumerate(arrived) if all(a)]
    assert [s.t for s in samples] == pytest.approx([points[i][0] for i in complete])
    for s, i in zip(samples, complete, strict=True):
        assert s.position == pytest.approx(points[i][1], abs=1e-3)
    assert asm.samples.incomplete == sum(sum(a) == 1 for a in arrived)
    assert asm.samples.lost == sum(not any(a) for a in arrived)
    assert asm.frames.rejected == {}
    assert asm.stats.received == len(points) - asm.samples.lost


def test_samples_of_a_counted_mapping_missing_a_part_forever_stay_bounded(tmp_path):
    """A part that never arrives leaves at most MAX_OPEN samples waiting; all count."""
    from adapters.canmap import MAX_OPEN

    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    xy_only = [f for i, f in enumerate(frames_for(mapping, helix(100))) if i % 2 == 0]
    asm = SampleAssembler(mapping)
    for frame in xy_only:
        assert asm.feed(frame) is None
        assert len(asm._open) <= MAX_OPEN
    asm.flush()
    assert asm.samples.incomplete == 100
    assert (asm.samples.counter_gaps, asm.samples.lost) == (0, 0)
