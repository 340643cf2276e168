"""Records per second each serial decoder sustains on one core (pure decoding, no I/O).

Usage::

    python scripts/bench_serial.py [--records 20000] [--chunk 4096] [--repeat 3] [--pty]

Each protocol's stream is built with the project's own encoders (two trackers,
realistic values), split into ``--chunk``-byte reads as a serial port would
return them, and fed to a fresh decoder; the best of ``--repeat`` runs is
reported.  ``--pty`` also measures the whole live path: a writer thread
feeding a pseudo-terminal as fast as it drains, read by a real
``SerialSource`` (pyserial), decoded and counted.  Pin to one core with ``taskset -c 0`` for a strict single-core
figure (the decoders are single-threaded either way).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from adapters.csvlines import CsvDecoder, format_line
from adapters.mavlink import MavlinkDecoder, MavlinkEncoder
from adapters.nmea import NmeaDecoder, format_gga
from adapters.polhemus import (
    PolhemusDecoder,
    encode_fastrak_binary,
    encode_liberty,
    format_fastrak_ascii,
)


def streams(n: int):
    enc = MavlinkEncoder()
    yield (
        "csv",
        CsvDecoder,
        {"units": "mm"},
        b"".join(
            format_line(0.001 * k, (k % 1000, 2.5, -1.25), str(1 + k % 2), units="mm")
            for k in range(n)
        ),
    )
    yield (
        "csv+checksum",
        CsvDecoder,
        {"checksum": "required"},
        b"".join(
            format_line(0.001 * k, (0.001 * (k % 1000), 2.5, -1.25), checksum=True)
            for k in range(n)
        ),
    )
    yield (
        "nmea",
        NmeaDecoder,
        {},
        b"".join(
            format_gga(0.1 * k, 41.5 + 1e-7 * k, -93.75, 270.0, geoid_sep_m=-31.4) for k in range(n)
        ),
    )
    yield (
        "polhemus liberty",
        PolhemusDecoder,
        {},
        b"".join(
            encode_liberty(1 + k % 2, (0.001 * (k % 1000), 0.2, 0.3), timestamp_ms=k)
            for k in range(n)
        ),
    )
    yield (
        "polhemus fastrak",
        PolhemusDecoder,
        {"variant": "fastrak"},
        b"".join(
            encode_fastrak_binary(1 + k % 2, (0.001 * (k % 1000), 0.2, 0.3)) for k in range(n)
        ),
    )
    yield (
        "polhemus fastrak-ascii",
        PolhemusDecoder,
        {"variant": "fastrak-ascii"},
        b"".join(format_fastrak_ascii(1 + k % 2, (0.001 * (k % 1000), 0.2, 0.3)) for k in range(n)),
    )
    yield (
        "mavlink",
        MavlinkDecoder,
        {},
        b"".join(enc.local_position_ned(k + 1, (0.001 * (k % 1000), 1.0, -2.0)) for k in range(n)),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=20000)
    parser.add_argument("--chunk", type=int, default=4096)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--pty", action="store_true", help="also time SerialSource over a pty")
    args = parser.parse_args(argv)
    print(f"{'protocol':24s} {'records/s':>12s} {'MB/s':>8s} {'bytes/rec':>9s}")
    for name, cls, options, data in streams(args.records):
        best = float("inf")
        for _ in range(args.repeat):
            dec = cls(**options)
            t0 = time.perf_counter()
            got = 0
            for i in range(0, len(data), args.chunk):
                got += len(dec.feed(data[i : i + args.chunk], 0.0).samples)
            got += len(dec.flush(0.0).samples)
            best = min(best, time.perf_counter() - t0)
            if got != args.records:
                raise SystemExit(f"{name}: decoded {got} of {args.records} records")
        rate = args.records / best
        print(
            f"{name:24s} {rate:12,.0f} {len(data) / best / 1e6:8.2f} {len(data) / args.records:9.1f}"
        )
        if args.pty:
            rate = pty_rate(cls(**options), data, args.records)
            print(
                f"{'  same over a pty':24s} {rate:12,.0f} {len(data) / args.records * rate / 1e6:8.2f}"
            )
    return 0


def pty_rate(decoder, data: bytes, n: int) -> float:
    """Records per second through a real SerialSource reading a pty fed by a thread."""
    import math
    import threading

    from adapters.serialcapture import PtyPlayer, chunks_from_bytes
    from adapters.serialport import SerialSource

    ready = threading.Event()
    player = PtyPlayer(chunks_from_bytes(data, chunk_size=4096), speed=math.inf, ready=ready)
    src = SerialSource(player.path, decoder, reconnect=False, on_open=ready.set)
    player.start()
    t0 = time.perf_counter()
    got, t_last = 0, t0
    for _ in src:  # the pty closes ~0.1 s after the last byte: time to the last sample
        got += 1
        t_last = time.perf_counter()
    elapsed = t_last - t0
    player.join(10)
    if got != n:
        raise SystemExit(f"over a pty: decoded {got} of {n} records")
    return n / elapsed


if __name__ == "__main__":
    raise SystemExit(main())
