"""polhemus-liberty: the record parser, and the plugin against the Liberty emulator."""

from __future__ import annotations

import statistics
import struct
import time
from collections import Counter

import pytest

from edge_agent.types import PluginError
from edge_agent_plugins import polhemus_liberty
from edge_agent_plugins.polhemus_liberty import BODY, LibertyParser
from hil_mocks.liberty import Liberty
from hil_mocks.pty_link import PtyLink
from serial_sink import Sink, wait_for

SENSORS = {"1": "thumb_tip", "2": "index_tip", "3": "wrist"}
STATION_OF = {v: int(k) for k, v in SENSORS.items()}


def record(station: int, frame: int, x_cm: float = 1.5, *, preamble: bytes = b"LY",
           size: int = BODY.size, error: int = 0) -> bytes:
    body = BODY.pack(frame, 0, x_cm, -2.0, 30.0, 1.0, 0.0, 0.0, 0.0)
    return preamble + bytes([station, ord("C"), error, 0]) + struct.pack("<H", size) + body


class Faults(Counter):
    def __call__(self, kind, detail="", n=1):
        self[kind] += n


def parse(chunks, stations=frozenset({1, 2, 3})):
    faults = Faults()
    parser = LibertyParser(set(stations), faults)
    out = []
    for i, chunk in enumerate(chunks):
        out += parser.feed(chunk, 1000 + i)
    return out, faults


def test_parser_reassembles_records_split_anywhere():
    stream = b"".join(record(s, f) for f in range(5) for s in (1, 2, 3))
    out, faults = parse([stream[i:i + 1] for i in range(len(stream))])
    assert [(r.station, r.frame) for r in out] == [(s, f) for f in range(5) for s in (1, 2, 3)]
    assert out[0].x_cm == 1.5 and out[0].qw == 1.0
    assert out[0].t_ns == 1000 + len(record(1, 0)) - 1  # the read that completed it
    assert not faults


def test_parser_resyncs_after_garbage_truncation_and_bad_headers():
    good = [record(1, 10), record(2, 10), record(3, 10)]
    stream = (b"\x00garbageLY" + good[0]  # garbage, even a stray preamble
              + record(2, 10)[:17]  # cut short: the next record starts inside it
              + good[2]
              + record(1, 11, size=12)  # wrong body size for the output list
              + record(9, 11)  # a station that is not configured
              + record(1, 11, error=0x10)  # the tracker flags an error
              + record(2, 11, x_cm=float("nan"))
              + record(3, 11, preamble=b"PA"))  # a Patriot's preamble is fine
    out, faults = parse([stream[:50], stream[50:51], stream[51:]])
    assert [(r.station, r.frame) for r in out] == [(1, 10), (3, 10), (3, 11)]
    assert faults["truncated_record"] == 1
    assert faults["bad_header"] >= 3  # LY stray, size 12, station 9
    assert faults["device_error"] == 1 and faults["implausible_record"] == 1
    assert faults["garbage"] > 0


def make_liberty(host, port: str, sink: Sink, **options):
    return host.get("tracker", "polhemus-liberty").create(
        {"port": port, "sensors": SENSORS, **options}, sink.ctx)


def check_samples(emu: Liberty, sink: Sink) -> list[float]:
    """Every sample equals what the emulator sent; returns host-time errors (ms)."""
    errors = []
    for s in sink.samples:
        assert (s.x_mm, s.y_mm, s.z_mm, s.qw, s.qx, s.qy, s.qz) == emu.pose_mm(
            s.frame, STATION_OF[s.sensor])
        errors.append((s.t_ns - emu.frame_time_ns(s.frame)) / 1e6)
    return errors


def test_continuous_session_rate_units_and_timing(host):
    sink = Sink()
    with Liberty(drift_ppm=-70, frame0=2**32 - 300) as emu:  # the frame count wraps at 1.25 s
        dev = make_liberty(host, emu.port, sink)
        dev.start()
        try:
            time.sleep(3.0)
        finally:
            dev.close()
        time.sleep(0.1)
    assert emu.commands[:5] == [b"P", b"F1", b"U1", b"O*,9,11,2,7", b"C"]
    assert emu.commands[-1] == b"P" and not emu.continuous
    frames = sorted({s.frame for s in sink.samples})
    # Only a reader stalled for longer than the pty buffer (~0.6 s here) loses bytes.
    why = f"stats {dev.stats}, bytes lost in the pty {emu.link.bytes_lost}"
    assert frames[0] < 2**32 < frames[-1]
    assert len(frames) >= 0.98 * (frames[-1] - frames[0] + 1), why
    assert len(frames) >= 0.98 * 3.0 * 240 - 30, why
    errors = check_samples(emu, sink)  # cm on the wire, mm in the samples
    settled = [abs(e) for s, e in zip(sink.samples, errors) if s.frame > frames[0] + 120]
    assert max(settled) < 2.0 and statistics.median(settled) < 1.0, (max(settled), why)
    if not emu.link.bytes_lost:
        assert len(sink.samples) == 3 * len(frames), why
        assert not {"garbage", "truncated_record", "dropped_frames"} & set(dev.stats), why


def test_faults_are_counted_and_only_good_records_come_through(host):
    sink = Sink()
    with Liberty(garbage_prob=0.02, truncate_prob=0.02, drop_prob=0.01, error_prob=0.01,
                 seed=11) as emu:
        dev = make_liberty(host, emu.port, sink)
        dev.start()
        try:
            time.sleep(2.5)
        finally:
            dev.close()
    check_samples(emu, sink)  # nothing corrupted slipped through
    frames = sorted({s.frame for s in sink.samples})
    sent = {(f.frame, s): o for f in emu.sent for s, o in f.outcome.items()
            if frames[0] <= f.frame <= frames[-1]}
    got = {(s.frame, STATION_OF[s.sensor]) for s in sink.samples}
    assert all(sent[k] == "ok" for k in got)
    ok = [k for k, o in sent.items() if o == "ok"]
    assert len(got) >= 0.97 * len(ok)  # a cut next to a good record may take it along
    outcomes = Counter(sent.values())
    assert outcomes["truncated"] and outcomes["error"] and outcomes["dropped"]
    stats = dev.stats
    assert stats["device_error"] == outcomes["error"]
    assert stats["dropped_frames"] == outcomes["dropped"] // 3
    assert stats["truncated_record"] > 0.5 * outcomes["truncated"] and stats["garbage"] > 0
    assert not sink.kinds("error")


def test_unplug_gives_one_error_and_streaming_resumes(host):
    sink = Sink()
    with Liberty() as emu:
        dev = make_liberty(host, emu.port, sink, reconnect_max_s=0.3)
        dev.start()
        try:
            assert wait_for(lambda: len(sink.samples) > 100, 2)
            emu.unplug()
            assert wait_for(lambda: sink.kinds("error"), 2)
            time.sleep(0.6)
            n = len(sink.samples)
            emu.replug()
            assert wait_for(lambda: len(sink.samples) > n + 100, 4)
        finally:
            dev.close()
    assert len(sink.kinds("error")) == 1 and dev.stats["reconnects"] == 1
    # The setup ran again on the new port: binary, cm, output list, continuous.
    assert emu.commands.count(b"C") == 2
    check_samples(emu, sink)


def test_silent_port_fails_at_start(host, monkeypatch):
    monkeypatch.setattr(polhemus_liberty, "SILENCE_S", 0.3)
    with PtyLink() as link:
        dev = make_liberty(host, link.port, Sink())
        with pytest.raises(PluginError, match="no Liberty records"):
            dev.start()


def test_sensor_keys_must_be_stations(host):
    with pytest.raises(PluginError, match="station numbers"):
        make_liberty(host, "/dev/null", Sink(), sensors={"0A": "wrist"})
