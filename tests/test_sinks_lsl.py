"""LSL sink: MoCap stream metadata and samples through a real liblsl inlet.

liblsl discovery is multicast at site scope by default, which would leave the
machine; the check runs in a child process whose ``LSL_APICFG`` restricts
resolution to the machine and disables IPv6 (protocols.md 5.1), inside a
private network namespace (``unshare --net``) when one can be made.
"""

from __future__ import annotations

import itertools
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


TWO_CLOCKS = textwrap.dedent(
    """
    import json
    import pylsl
    from adapters.lslsink import open_url
    from mlsstream.sample import Sample

    # MAVLink's two trackers: seconds since boot and Unix time, 1.7e9 s apart
    clocks = {"local": 60.0, "mocap": 1_700_000_000.0}
    sink = open_url("two-clocks")
    inlets, before = {}, {}
    for tracker, t0 in clocks.items():
        before[tracker] = pylsl.local_clock()
        sink.write(Sample(t0, (1.0, 0.0, 0.0), tracker))  # sets the offset, creates the outlet
        found = pylsl.resolve_byprop("source_id", f"mlsstream:two-clocks:{tracker}", 1, 10.0)
        inlets[tracker] = pylsl.StreamInlet(found[0])
        inlets[tracker].open_stream(10.0)
    for i in range(1, 11):
        for tracker, t0 in clocks.items():
            sink.write(Sample(t0 + 0.01 * i, (1.0, 0.0, 0.0), tracker))
    stamps = {tracker: [inlet.pull_sample(10.0)[1] for _ in range(10)]
              for tracker, inlet in inlets.items()}
    print(json.dumps({"before": before, "after": pylsl.local_clock(), "stamps": stamps}))
    sink.close()
    """
)


def _run_child(tmp_path, code):
    """Run ``code`` in a child restricted to the machine (and its own network namespace if
    one can be made); return the JSON of its last output line."""
    config = tmp_path / "lsl_api.cfg"
    config.write_text("[multicast]\nResolveScope = machine\n\n[ports]\nIPv6 = disable\n")
    env = dict(os.environ, LSL_APICFG=str(config), PYTHONPATH=str(ROOT))
    command = [sys.executable, "-c", code]
    if shutil.which("unshare") and subprocess.run(["unshare", "--net", "true"], check=False,
                                                  capture_output=True).returncode == 0:
        script = "ip link set lo up 2>/dev/null; exec \"$@\""
        command = ["unshare", "--net", "sh", "-c", script, "sh", *command]
    done = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_lsl_stream_has_mocap_metadata_and_delivers_samples(tmp_path):
    result = _run_child(tmp_path, CHILD)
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


def test_lsl_trackers_on_unrelated_clocks_each_get_their_own_offset(tmp_path):
    result = _run_child(tmp_path, TWO_CLOCKS)
    for tracker in ("local", "mocap"):
        stamps = result["stamps"][tracker]
        assert len(stamps) == 10
        # sample i is 0.01 * i s after the tracker's first, which was written on the LSL
        # clock between `before` and `after` (not 1.7e9 s away from it)
        first = stamps[0] - 0.01
        assert result["before"][tracker] - 1e-6 <= first <= result["after"] + 1e-6, (tracker, stamps)
        steps = [b - a for a, b in itertools.pairwise(stamps)]
        assert steps == pytest.approx([0.01] * 9, abs=1e-6)  # each keeps its source intervals


def test_a_push_that_fails_mid_batch_counts_only_the_unpushed_samples_as_failed():
    """write_many raises with ``written``: the samples pushed before the failure, which the
    run counts as written (the whole batch was counted as failed).  The outlet is a stand-in
    whose third push fails (liblsl's push cannot be made to fail on demand); no stream is
    created, so nothing is announced on the network."""
    from adapters.lslsink import LslSink
    from mlsstream.pipeline import PassThroughSmoother, run
    from mlsstream.sample import Sample

    class ThirdPushFails:
        def __init__(self) -> None:
            self.pushed: list[float] = []

        def push_sample(self, values, timestamp) -> None:
            if len(self.pushed) == 2:
                raise RuntimeError("push failed")
            self.pushed.append(timestamp)

    sink = LslSink("mlsstream-test")
    outlet = sink.outlets["0"] = ThirdPushFails()
    samples = [Sample(0.01 * i, (0.1, 0.2, 0.3)) for i in range(10)]
    with pytest.raises(RuntimeError) as err:
        sink.write_many(samples)
    assert err.value.written == 2
    outlet.pushed.clear()
    stats = run([samples], PassThroughSmoother(), [sink], sink_queue_size=100)
    (s,) = stats.sinks
    assert s.written == len(outlet.pushed) == 2  # every later push fails: the same outlet
    assert s.failed == {"RuntimeError": 8}
