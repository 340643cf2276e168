"""LSL sink: MoCap stream metadata and samples through a real liblsl inlet.

liblsl discovery is multicast at site scope by default, which would leave the
machine; the check runs in a child process whose ``LSL_APICFG`` restricts
resolution to the machine and disables IPv6 (protocols.md 5.1), inside a
private network namespace (``unshare --net``) when one can be made.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("pylsl")

ROOT = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent(
    """
    import json, sys
    import pylsl
    from adapters.lslsink import open_url
    from mlsstream.sample import Sample

    sink = open_url("test-rig?rate=120&unit=millimeters&format=double64")
    samples = [Sample(10.0 + i / 120, (0.001 * i, -0.5, 1.25), "wand") for i in range(240)]
    sink.write(samples[0])  # creates the outlet
    found = pylsl.resolve_byprop("source_id", "mlsstream:test-rig:wand", 1, 10.0)
    inlet = pylsl.StreamInlet(found[0])
    info = inlet.info(10.0)
    inlet.open_stream(10.0)
    for s in samples[1:]:
        sink.write(s)
    got = []
    while len(got) < 239:
        values, stamp = inlet.pull_sample(10.0)
        if values is None:
            break
        got.append((values, stamp))
    channels = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        channels.append({k: ch.child_value(k) for k in ("label", "marker", "type", "unit")})
        ch = ch.next_sibling()
    print(json.dumps({"type": info.type(), "name": info.name(), "rate": info.nominal_srate(),
                      "count": info.channel_count(), "channels": channels,
                      "values": [v for v, _ in got], "stamps": [t for _, t in got]}))
    sink.close()
    """
)


def test_lsl_stream_has_mocap_metadata_and_delivers_samples(tmp_path):
    config = tmp_path / "lsl_api.cfg"
    config.write_text("[multicast]\nResolveScope = machine\n\n[ports]\nIPv6 = disable\n")
    env = dict(os.environ, LSL_APICFG=str(config), PYTHONPATH=str(ROOT))
    command = [sys.executable, "-c", CHILD]
    if shutil.which("unshare") and subprocess.run(["unshare", "--net", "true"], check=False,
                                                  capture_output=True).returncode == 0:
        script = "ip link set lo up 2>/dev/null; exec \"$@\""
        command = ["unshare", "--net", "sh", "-c", script, "sh", *command]
    done = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["type"] == "MoCap"
    assert result["name"] == "test-rig wand"
    assert result["rate"] == 120
    assert result["count"] == 3
    assert result["channels"] == [
        {"label": f"wand_{a}", "marker": "wand", "type": f"Position{a}", "unit": "millimeters"}
        for a in "XYZ"]
    assert len(result["values"]) == 239
    assert result["values"][0] == pytest.approx([1.0, -500.0, 1250.0])  # metres -> millimetres
    steps = [b - a for a, b in zip(result["stamps"], result["stamps"][1:], strict=False)]
    assert steps == pytest.approx([1 / 120] * 238, abs=1e-6)  # source intervals are kept
