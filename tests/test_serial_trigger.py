"""serial-trigger against the trigger-box emulator, through a pseudo-terminal."""

from __future__ import annotations

import statistics
import time

import pytest

from edge_agent.types import PluginError
from hil_mocks.trigger_box import WRAP, TriggerBox
from serial_sink import Sink, wait_for


def make_trigger(host, port: str, sink: Sink, **options):
    return host.get("trigger", "serial-trigger").create({"port": port, **options}, sink.ctx)


def timing_errors_us(box: TriggerBox, sink: Sink):
    """Per received edge: (event t_ns - true host time) in µs; also checks the raw fields."""
    truth = {(t.kind, t.seq): t for t in box.truth if t.kind in ("T", "GO")}
    errors = []
    for e in sink.kinds("go", "ttl"):
        t = truth[("GO" if e.kind == "go" else "T", e.seq)]
        assert e.device_t_us == t.device_us  # unwrapped, across the wrap
        assert e.source == f"serial-trigger:{box.port}"
        errors.append((e.t_ns - t.event_ns) / 1e3)
    return errors


def test_registered_with_declared_options(host):
    p = host.get("trigger", "serial-trigger")
    assert p.available
    assert p.options["port"].required
    assert p.options["baudrate"].default == 115200
    assert p.options["ping_interval_s"].default == 1.0


@pytest.mark.slow
def test_timing_and_drift_with_a_wrapping_drifting_clock(host):
    """30 s: events within 1 ms median / 5 ms worst of truth, drift within 10 ppm."""
    sink = Sink()
    now = time.monotonic_ns()
    gos = [now + int(s * 1e9) for s in (1.5, 6.5, 12.5, 18.5, 24.5)]
    with TriggerBox(drift_ppm=73.0, jitter_us=300, start_us=WRAP - 8_000_000,
                    ttl_interval_s=0.02, go_schedule_ns=gos) as box:
        dev = make_trigger(host, box.port, sink, ping_interval_s=0.5)
        dev.start()
        try:
            time.sleep(15)
            dev.send_go()
            time.sleep(15.5)
        finally:
            dev.close()
    sent = [t for t in box.truth if t.kind in ("T", "GO") and t.delivered]
    assert max(t.device_us for t in sent) > WRAP > min(t.device_us for t in sent)  # it wrapped
    errors = timing_errors_us(box, sink)
    assert len(errors) >= len(sent) - 2  # only lines still in flight at close may be missing
    abs_err = [abs(e) for e in errors]
    assert statistics.median(abs_err) < 1000, statistics.median(abs_err)
    assert max(abs_err) < 5000, max(abs_err)
    fit = dev.clock.fit
    assert fit.ready and abs(fit.drift_ppm - 73.0) < 10, fit.drift_ppm
    # The host's GO went out as a cue event and the box answered with a go line.
    cues = sink.kinds("cue")
    assert len(cues) == 1 and any(cmd == b"GO" for _, cmd in box.commands)
    assert len(sink.kinds("go")) == 6
    assert any(e.t_ns > cues[0].t_ns for e in sink.kinds("go"))
    # Every line and every answered probe left a raw pair for offline refits.
    kinds = [p.kind for p in sink.pairs]
    assert kinds.count("probe") == dev.stats["pongs"] >= 50
    assert kinds.count("read") == len(errors)
    assert all(p.rtt_ns > 0 for p in sink.pairs if p.kind == "probe")
    assert dev.stats.get("malformed_line", 0) == 0 and dev.stats.get("dropped_lines", 0) == 0


def test_malformed_and_dropped_lines_are_counted_and_skipped(host):
    sink = Sink()
    with TriggerBox(start_us=WRAP - 1_500_000, drift_ppm=-40, ttl_interval_s=0.005,
                    malformed_prob=0.05, drop_prob=0.05, seed=3) as box:
        dev = make_trigger(host, box.port, sink, ping_interval_s=0.25)
        dev.start()
        try:
            time.sleep(1.0)
            box.inject(b"\x00\xff" * 100 + b"\n")  # line noise, far longer than any line
            box.inject(b"T," + b"9" * 300 + b"\n")
            time.sleep(2.0)
        finally:
            dev.close()
    injected = [t for t in box.truth if t.kind == "malformed"]
    assert len(injected) > 5
    assert dev.stats["overlong_line"] == 2
    assert dev.stats["malformed_line"] == len(injected) - 2
    ttl = [t for t in box.truth if t.kind == "T"]
    last_received = max(e.seq for e in sink.kinds("ttl"))
    lost_before = sum(1 for t in ttl if not t.delivered and t.seq < last_received)
    assert lost_before > 5
    assert dev.stats["dropped_lines"] == lost_before
    # Nothing delivered was lost, and the good lines still carry the right times.
    delivered = {t.seq for t in ttl if t.delivered and t.seq <= last_received}
    assert delivered == {e.seq for e in sink.kinds("ttl")}
    errors = [abs(e) for e in timing_errors_us(box, sink)]
    assert statistics.median(errors) < 1000
    assert not sink.kinds("error")


def test_unplugged_port_gives_one_error_then_resumes(host):
    sink = Sink()
    with TriggerBox(ttl_interval_s=0.01, drift_ppm=25) as box:
        dev = make_trigger(host, box.port, sink, ping_interval_s=0.2, reconnect_max_s=0.4)
        dev.start()
        try:
            assert wait_for(lambda: len(sink.kinds("ttl")) > 50, 3)
            box.unplug()
            assert wait_for(lambda: sink.kinds("error"), 2)
            time.sleep(1.0)  # several failed reopen attempts: still one error event
            errors = sink.kinds("error")
            assert len(errors) == 1 and errors[0].detail.startswith(f"{box.port}: ")
            n_before = len(sink.kinds("ttl"))
            unplugged_at = time.monotonic_ns()
            box.replug()
            assert wait_for(lambda: len(sink.kinds("ttl")) > n_before + 50, 4)
        finally:
            dev.close()
    assert dev.stats["disconnects"] == 1 and dev.stats["reconnects"] == 1
    after = [e for e in sink.kinds("ttl") if e.t_ns > unplugged_at]
    truth = {t.seq: t for t in box.truth if t.kind == "T"}
    errs = [abs(e.t_ns - truth[e.seq].event_ns) / 1e3 for e in after]
    assert statistics.median(errs) < 1000  # the fresh clock fit after the reconnect is good too
    assert {p.clock for p in sink.pairs} == {dev.source, dev.source + "#2"}


def test_missing_port_fails_at_start_with_the_path(host, tmp_path):
    sink = Sink()
    dev = make_trigger(host, str(tmp_path / "ttyNONE"), sink)
    with pytest.raises(PluginError, match="ttyNONE"):
        dev.start()
    with pytest.raises(PluginError, match="disconnected"):
        dev.send_go()


def test_a_box_that_stops_answering_pings_counts_as_lost(host):
    sink = Sink()
    with TriggerBox() as box:
        dev = make_trigger(host, box.port, sink, ping_interval_s=0.1, reconnect_max_s=0.2)
        dev.start()
        try:
            assert wait_for(lambda: dev.stats.get("pongs", 0) >= 2, 2)
            box.answer_pings = False
            assert wait_for(lambda: sink.kinds("error"), 3)
            assert "no PONG" in sink.kinds("error")[0].detail
            box.answer_pings = True
            assert wait_for(lambda: dev.stats.get("reconnects", 0) == 1, 3)
        finally:
            dev.close()
    assert len(sink.kinds("error")) == 1


def test_a_corrupted_counter_is_a_fault_and_its_event_keeps_its_read_time(host):
    sink = Sink()
    dev = make_trigger(host, "/dev/null", sink)  # fed lines by hand: no port, no thread
    h0 = 10**13
    for seq in range(1, 300):  # an edge every 10 ms, read 50 µs later
        dev_us = 1_000_000 + seq * 10_000
        if seq == 150:
            dev_us ^= 1 << 30  # one bit error: 18 minutes ahead
        dev._line(f"T,{seq},{dev_us}".encode(), h0 + seq * 10_000_000 + 50_000)
    events = sink.kinds("ttl")
    assert len(events) == 299 and events[149].t_ns == h0 + 150 * 10_000_000 + 50_000
    errors = [e.t_ns - (h0 + e.seq * 10_000_000) for e in events if e.seq != 150]
    assert max(abs(e) for e in errors) <= 50_000
    assert dev.stats["implausible_counter"] == 1 and len(sink.pairs) == 299  # all emitted


def test_a_port_where_nothing_answers_fails_at_start(host):
    """A wrong port or a box without the firmware started fine and recorded a whole session
    without a GO or an error."""
    from hil_mocks.pty_link import PtyLink

    with PtyLink() as link:
        dev = make_trigger(host, link.port, Sink(), ping_interval_s=1.0)
        t0 = time.monotonic()
        with pytest.raises(PluginError, match=f"{link.port}: no PONG within 2 s"):
            dev.start()
        assert time.monotonic() - t0 < 5
        dev.close()
