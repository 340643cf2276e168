"""Data for the CAN tests: the example tracker DBC (protocols.md 4.11) and mapping files.

Every fixture is generated here (text written by the tests, frames made by
``adapters.canmap.encode_sample`` and python-can writers); nothing is copied from
../shared/data.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

#: The example tracker DBC: XY/Z split, a multiplexed message, a CAN FD float message,
#: plus TRK_POS_XYC, an XY frame with its own counter (a counted split layout).
TRACKER_DBC = """VERSION ""
NS_ :
    SIG_VALTYPE_
BS_:
BU_: TRK HOST
BO_ 784 TRK_POS_XY: 8 TRK
 SG_ PosX : 0|32@1- (0.0001,0) [-214748.3648|214748.3647] "m" HOST
 SG_ PosY : 32|32@1- (0.0001,0) [-214748.3648|214748.3647] "m" HOST
BO_ 785 TRK_POS_Z: 8 TRK
 SG_ PosZ : 0|32@1- (0.0001,0) [-214748.3648|214748.3647] "m" HOST
 SG_ Counter : 32|8@1+ (1,0) [0|255] "" HOST
BO_ 786 TRK_POS_MUX: 8 TRK
 SG_ Axis M : 0|8@1+ (1,0) [0|2] "" HOST
 SG_ PosX m0 : 8|24@1- (0.001,0) [-8388.608|8388.607] "m" HOST
 SG_ PosY m1 : 8|24@1- (0.001,0) [-8388.608|8388.607] "m" HOST
 SG_ PosZ m2 : 8|24@1- (0.001,0) [-8388.608|8388.607] "m" HOST
 SG_ MuxCounter : 32|8@1+ (1,0) [0|255] "" HOST
BO_ 787 TRK_POS_FD: 16 TRK
 SG_ X : 0|32@1- (1,0) [0|0] "m" HOST
 SG_ Y : 32|32@1- (1,0) [0|0] "m" HOST
 SG_ Z : 64|32@1- (1,0) [0|0] "m" HOST
 SG_ TimeUs : 96|32@1+ (1,0) [0|0] "us" HOST
BO_ 788 TRK_POS_XYC: 8 TRK
 SG_ PosXmm : 0|24@1- (1,0) [-8388608|8388607] "mm" HOST
 SG_ PosYmm : 24|24@1- (1,0) [-8388608|8388607] "mm" HOST
 SG_ Counter : 48|8@1+ (1,0) [0|255] "" HOST
BO_ 789 TRK_POS_ZC: 8 TRK
 SG_ PosZmm : 0|24@1- (1,0) [-8388608|8388607] "mm" HOST
 SG_ Counter : 48|8@1+ (1,0) [0|255] "" HOST
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 787 14;
SIG_VALTYPE_ 787 X : 1;
SIG_VALTYPE_ 787 Y : 1;
SIG_VALTYPE_ 787 Z : 1;
"""

#: The tracker DBC plus TRK_POS_Z_EXT: a Z message on the *extended* id 0x311, the same number
#: as the standard TRK_POS_Z (the DBC writes extended ids with bit 31 set: 0x80000311).
EXTENDED_Z_DBC = TRACKER_DBC.replace(
    "BA_DEF_ BO_",
    """BO_ 2147484433 TRK_POS_Z_EXT: 8 TRK
 SG_ PosZ : 0|32@1- (0.0001,0) [-214748.3648|214748.3647] "m" HOST
 SG_ Counter : 32|8@1+ (1,0) [0|255] "" HOST
BA_DEF_ BO_""",
    1,
)

#: Split XY (standard 0x310) / Z (extended 0x311) mapping for EXTENDED_Z_DBC.
EXTENDED_Z_MAP = """[can.map]
x = { message = "TRK_POS_XY", signal = "PosX" }
y = { message = "TRK_POS_XY", signal = "PosY" }
z = { message = "TRK_POS_Z_EXT", signal = "PosZ" }
counter = { message = "TRK_POS_Z_EXT", signal = "Counter" }
window = 0.005
"""

#: Lines that make cantools 45 refuse the file (undefined frame id / undefined signal).
ORPHAN_LINES = """VAL_ 999 Ghost 0 "off" 1 "on" ;
VAL_ 785 NoSuchSignal 0 "a" 1 "b" ;
SIG_VALTYPE_ 787 W : 1;
VAL_ 785 Counter 0 "start" ;
"""

#: Mapping files, one per layout.
MAPS = {
    # XY in one frame, Z with counter in another: no counter in every part -> time window.
    "split": """
[can.map]
x = { message = "TRK_POS_XY", signal = "PosX" }
y = { message = "TRK_POS_XY", signal = "PosY" }
z = { message = "TRK_POS_Z",  signal = "PosZ" }
counter = { message = "TRK_POS_Z", signal = "Counter" }
window = 0.005
""",
    # Split with a counter in each part, millimetre signals.
    "counted": """
[can.map]
x = { message = "TRK_POS_XYC", signal = "PosXmm" }
y = { message = "TRK_POS_XYC", signal = "PosYmm" }
z = { message = "TRK_POS_ZC",  signal = "PosZmm" }
counter = [{ message = "TRK_POS_XYC", signal = "Counter" },
           { message = "TRK_POS_ZC",  signal = "Counter" }]
scale_to_m = 0.001
""",
    # One multiplexed message, three multiplexer values, counter shared.
    "mux": """
[can.map]
x = { message = "TRK_POS_MUX", signal = "PosX", mux = 0 }
y = { message = "TRK_POS_MUX", signal = "PosY", mux = 1 }
z = { message = "TRK_POS_MUX", signal = "PosZ" }
counter = { message = 786, signal = "MuxCounter" }
""",
    # CAN FD, float32 signals, device timestamp in microseconds.
    "fd": """
[can.map]
x = { message = "TRK_POS_FD", signal = "X" }
y = { message = "TRK_POS_FD", signal = "Y" }
z = { message = "TRK_POS_FD", signal = "Z" }
timestamp = { message = "TRK_POS_FD", signal = "TimeUs", scale = 1e-6 }
""",
}


#: One CAN FD frame carrying x, y, z as int32 micrometres (the emulation and log round trips).
MICROMETRE_FD_DBC = """VERSION ""
NS_ :
BS_:
BU_: TRK HOST
BO_ 800 TRK_POS_UM: 12 TRK
 SG_ X : 0|32@1- (1e-06,0) [-2147.483648|2147.483647] "m" HOST
 SG_ Y : 32|32@1- (1e-06,0) [-2147.483648|2147.483647] "m" HOST
 SG_ Z : 64|32@1- (1e-06,0) [-2147.483648|2147.483647] "m" HOST
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 800 14;
"""

MICROMETRE_FD_MAP = """[can.map]
x = { message = "TRK_POS_UM", signal = "X" }
y = { message = "TRK_POS_UM", signal = "Y" }
z = { message = "TRK_POS_UM", signal = "Z" }
"""


def write_mapping_files(
    folder: Path, dbc_text: str, map_text: str, *, map_name: str = "map.toml"
) -> tuple[Path, Path]:
    """Write ``tracker.dbc`` and the mapping file ``map_name`` into ``folder``; return both paths."""
    dbc = folder / "tracker.dbc"
    dbc.write_text(dbc_text, encoding="ascii")
    toml = folder / map_name
    toml.write_text(map_text, encoding="utf-8")
    return dbc, toml


def write_tracker_files(folder: Path, layout: str, *, orphans: bool = False) -> tuple[Path, Path]:
    """Write ``tracker.dbc`` and ``<layout>.toml`` into ``folder``; return both paths."""
    return write_mapping_files(
        folder,
        TRACKER_DBC + (ORPHAN_LINES if orphans else ""),
        MAPS[layout],
        map_name=f"{layout}.toml",
    )


def helix(n: int, rate: float = 100.0, t0: float = 1000.0) -> list[tuple[float, tuple]]:
    """``n`` (t, (x, y, z)) points of a helix in metres at ``rate`` Hz."""
    out = []
    for i in itertools.islice(itertools.count(), n):
        t = t0 + i / rate
        a = 2 * math.pi * i / 50
        out.append((t, (0.5 * math.cos(a), 0.5 * math.sin(a), 0.2 + 0.01 * (i % 500))))
    return out
