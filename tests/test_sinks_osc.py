"""OSC sink against a real python-osc server on 127.0.0.1 (VRChat tracker addresses)."""

from __future__ import annotations

import re
import threading
import time

import pytest

pytest.importorskip("pythonosc")

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from adapters.oscsink import OscSink, format_osc, open_url, parse_axes, parse_tracker_slots
from mlsstream.cli import main
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, Sample


@pytest.fixture
def osc_server():
    got: list[tuple] = []
    arrived = threading.Condition()

    def handler(address, *args):
        with arrived:
            got.append((address, args))
            arrived.notify_all()

    dispatcher = Dispatcher()
    dispatcher.set_default_handler(handler)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()

    def wait_for(n):
        with arrived:
            arrived.wait_for(lambda: len(got) >= n, timeout=10)
        return got

    yield server.server_address[1], wait_for
    server.shutdown()
    server.server_close()


def test_format_and_axes():
    assert format_osc(Sample(0, (1.0, 2.0, 3.0)), "head", parse_axes("x,y,-z")) == (
        "/tracking/trackers/head/position", (1.0, 2.0, -3.0))
    for bad in ("x,y", "x,x,z", "a,b,c", "x,y,z,x"):
        with pytest.raises(ConfigError, match="axes"):
            parse_axes(bad)
    assert parse_tracker_slots("left:1,hmd:head") == {"left": "1", "hmd": "head"}
    with pytest.raises(ConfigError, match="trackers"):
        parse_tracker_slots("left:9")


@pytest.mark.parametrize(("text", "rule"), [
    ("left:1,right:1", "each slot once, got slot 1 for 'left' and 'right'"),
    ("left:head,hmd:head", "each slot once, got slot head for 'left' and 'hmd'"),
    ("left:1,left:2", "each tracker once, got 'left' twice"),
    (":1", "id:1..8 or id:head, got ':1'"),
])
def test_tracker_slots_are_refused_unless_each_id_and_slot_is_named_once(text, rule):
    with pytest.raises(ConfigError, match=f"^osc sink trackers must .*{re.escape(rule)}"):
        open_url(f"//127.0.0.1:9?trackers={text}")


def test_a_tracker_mapping_given_directly_is_checked_too():
    with pytest.raises(ConfigError, match="trackers must use each slot once"):
        OscSink(trackers={"left": "2", "right": "2"})
    with pytest.raises(ConfigError, match=re.escape("trackers must map each id to a slot 1..8 or head")):
        OscSink(trackers={"left": "9"})


def test_messages_and_bundles_reach_a_real_server(osc_server):
    port, wait_for = osc_server
    sink = open_url(f"//127.0.0.1:{port}?trackers=hmd:head&double=1")
    samples = [Sample(0.01 * i, (0.1 * i, 0.2, 1.5), tr) for i in range(30) for tr in ("hmd", "3", "a")]
    samples.append(Sample(1.0, (float("nan"),) * 3, "a", Flag.MISSING))
    sink.write(samples[0])
    sink.write_many(samples[1:])  # 89 samples: several bundles
    got = wait_for(90)
    sink.close()
    assert len(got) == 90
    assert sink.gaps == 1
    assert sink.skipped == {"gap": 1}  # what the pipeline reports as not sent
    assert sink.slots == {"hmd": "head", "3": "3", "a": "8"}  # other ids: from slot 8 down
    assert got[0] == ("/tracking/trackers/head/position", (0.0, 1.5, 0.2))  # default axes x,z,y
    by_address = {}
    for address, args in got:
        by_address.setdefault(address, []).append(args)
    assert sorted(by_address) == [f"/tracking/trackers/{s}/position" for s in ("3", "8", "head")]
    assert [args[0] for args in by_address["/tracking/trackers/8/position"]] == [
        0.1 * i for i in range(30)]  # doubles: exact


def test_numbered_ids_keep_their_slot_when_another_id_comes_first(osc_server, tmp_path, capsys):
    """A replay with ids 0, 1, 2 (x = id) through `mlsstream run --raw --sink osc://`: 1 and 2
    arrive on slots 1 and 2 (id 0, seen first, took slot 1 and moved them up one)."""
    from adapters.recordings import write_csv
    from mlsstream.cli import main

    port, wait_for = osc_server
    recording = tmp_path / "ids012.csv"
    write_csv(recording, [Sample(0.01 * k, (float(i), 0.0, 1.0), str(i))
                          for k in range(5) for i in (0, 1, 2)])
    assert main(["run", f"replay:{recording}?speed=0", "--raw", "-q",
                 "--sink", f"osc://127.0.0.1:{port}"]) == 0
    got = wait_for(15)
    assert len(got) == 15
    x_by_address: dict[str, set[float]] = {}
    for address, args in got:
        x_by_address.setdefault(address, set()).add(args[0])  # OSC X is the sample's x
    assert x_by_address == {"/tracking/trackers/1/position": {1.0},
                            "/tracking/trackers/2/position": {2.0},
                            "/tracking/trackers/8/position": {0.0}}


def test_other_ids_never_take_the_slot_of_ids_counted_from_one(osc_server):
    """Ids 1..3 and five other ids, others first: every numbered id keeps its slot."""
    port, wait_for = osc_server
    sink = open_url(f"//127.0.0.1:{port}")
    for tracker in ("a", "b", "c", "d", "e", "3", "1", "2"):
        sink.write(Sample(0.0, (0.0, 0.0, 0.0), tracker))
    assert len(wait_for(8)) == 8
    sink.close()
    assert sink.slots == {"a": "8", "b": "7", "c": "6", "d": "5", "e": "4",
                          "3": "3", "1": "1", "2": "2"}


def test_more_than_eight_trackers_are_counted_not_sent(osc_server):
    port, wait_for = osc_server
    sink = open_url(f"//127.0.0.1:{port}")
    for i in range(10):
        sink.write(Sample(0.0, (0.0, 0.0, 0.0), f"m{i}"))
    assert len(wait_for(8)) == 8
    sink.close()
    assert dict(sink.unmapped) == {"m8": 1, "m9": 1}
    assert sink.skipped == {"unmapped": 2}


def test_a_bad_port_is_reported_with_the_url_as_typed():
    with pytest.raises(ConfigError, match=re.escape("got 'osc://127.0.0.1:notaport'")):
        open_url("//127.0.0.1:notaport")


def test_a_run_counts_what_the_osc_sink_did_not_send_apart_from_what_it_wrote(
    osc_server, tmp_path, capsys
):
    """10 trackers (2 beyond the 8 slots) x 20 samples and a gap: 160 sent, 41 not.

    The summary used to say ``written 201``: the whole batch counted as sent.
    """
    port, wait_for = osc_server
    rows = [f"{0.01 * i!r},{0.1 * k!r},0.0,1.0,T{k}" for i in range(20) for k in range(10)]
    recording = tmp_path / "ten.csv"
    recording.write_text("\n".join(["t,x,y,z,id", *rows, "0.2,nan,nan,nan,T0"]) + "\n")
    assert main(["run", f"replay:{recording}?speed=0", "--raw",
                 "--sink", f"osc://127.0.0.1:{port}"]) == 0
    err = capsys.readouterr().err
    assert "received 201 = emitted 201 + rejected 0 + dropped 0" in err
    sink_line = f"sink osc://127.0.0.1:{port}: written 160, dropped 0, not sent: gap 1, unmapped 40"
    assert sink_line in err
    wait_for(160)
    time.sleep(0.3)  # let anything more arrive: nothing should
    got = wait_for(160)
    assert len(got) == 160
    assert {address for address, _ in got} == {
        f"/tracking/trackers/{slot}/position" for slot in range(1, 9)}


def test_a_send_that_fails_mid_batch_counts_only_the_unsent_samples_as_failed(osc_server):
    """A batch of 60 goes out as bundles of 24; the second send fails.  The whole batch was
    counted as failed, though the first bundle's 24 samples had reached the server.

    The failure is injected (a real client whose second ``send`` raises ENOBUFS): a UDP send
    on loopback cannot be made to fail on demand.
    """
    import errno

    from pythonosc.udp_client import UDPClient

    from mlsstream.pipeline import PassThroughSmoother, run

    port, wait_for = osc_server

    class SecondSendFails(UDPClient):
        calls = 0

        def send(self, content):
            SecondSendFails.calls += 1
            if SecondSendFails.calls == 2:
                raise OSError(errno.ENOBUFS, "No buffer space available")
            super().send(content)

    sink = OscSink("127.0.0.1", port)
    sink.close()  # its own client's socket; the sink closes the one given it
    sink.client = SecondSendFails("127.0.0.1", port)
    samples = [Sample(0.01 * i, (0.1, 0.2, 0.3)) for i in range(60)]
    stats = run([samples], PassThroughSmoother(), [sink], sink_queue_size=100)
    (s,) = stats.sinks
    # one batch of 60 (the queue held them all), or more batches when the writer was quick
    assert s.written + sum(s.failed.values()) == 60
    assert s.failed == {"OSError": 60 - s.written}
    assert 24 <= s.written < 60
    got = wait_for(s.written)
    time.sleep(0.3)
    assert len(got) == s.written
