"""Frames per second decoded by the CAN adapter on one core.

Three stages, each for the example layouts (tracker DBC of protocols.md 4.11 and the raw
layouts):

* ``assembler``: ``SampleAssembler.feed`` on pre-built frames (cantools decoding + assembly);
* ``log``: ``CanSource`` over a candump ``.log`` file written by python-can (file parsing too);
* ``virtual``: ``CanSource`` receiving from python-can's ``virtual`` bus (bus overhead too;
  the sender runs first, so this is a single-threaded drain of the receive queue).

Usage: ``python scripts/bench_can.py [--samples N]``.  Prints one line per layout and stage.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can

from adapters.canbus import open_url
from adapters.canmap import SampleAssembler, encode_sample, load_mapping, raw_mapping
from mlsstream.sample import Sample
from tests.canfixtures import helix, write_tracker_files

LAYOUTS = ("int16mm", "float32", "split", "counted", "mux", "fd")


def frames_for(mapping, n):
    out = []
    for i, (t, p) in enumerate(helix(n, rate=1000.0)):
        for k, f in enumerate(encode_sample(mapping, Sample(t, p), counter=i)):
            f.timestamp = t + k * 1e-5
            out.append(f)
    return out


def timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20_000, help="samples per layout")
    args = parser.parse_args(argv)
    print(f"python-can {can.__version__}; {args.samples} samples per layout; one thread")
    print(f"{'layout':<9} {'frames/sample':>13} {'stage':<10} {'frames/s':>10} {'samples/s':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for layout in LAYOUTS:
            if layout in ("int16mm", "float32"):
                mapping, options = raw_mapping(layout), f"raw={layout}"
            else:
                dbc, toml = write_tracker_files(folder, layout)
                mapping, options = load_mapping(toml, dbc), f"map={toml}&dbc={dbc}"
            frames = frames_for(mapping, args.samples)
            per = len(mapping.parts)

            asm = SampleAssembler(mapping)
            samples, dt = timed(lambda asm=asm, frames=frames: asm.feed_all(frames))
            rows = [("assembler", len(frames), len(samples), dt)]

            path = folder / f"{layout}.log"
            with can.Logger(str(path)) as writer:
                for f in frames:
                    writer.on_message_received(f)
            source = open_url(f"log:{path}?{options}&speed=0")
            samples, dt = timed(lambda source=source: list(source))
            rows.append(("log", source.frames.received, len(samples), dt))

            channel = f"bench-{uuid.uuid4().hex[:6]}"
            source = open_url(f"virtual/{channel}?{options}&idle_timeout=0.05&fd=1")
            with can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as tx:
                for f in frames:
                    tx.send(f)
            samples, dt = timed(lambda source=source: list(source))
            source.close()
            rows.append(("virtual", source.frames.received, len(samples), dt - 0.05))

            for stage, n_frames, n_samples, seconds in rows:
                if n_samples != args.samples:
                    print(f"  warning: {stage} decoded {n_samples} samples", file=sys.stderr)
                print(f"{layout:<9} {per:>13} {stage:<10} {n_frames / seconds:>10,.0f} "
                      f"{n_samples / seconds:>10,.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
