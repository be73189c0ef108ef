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


def parse(chunks):
    faults = Faults()
    parser = LibertyParser(faults)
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
              + record(17, 11)  # no such station
              + record(1, 11, error=0x10)  # the tracker flags an error
              + record(2, 11, x_cm=float("nan"))
              + record(3, 11, preamble=b"PA"))  # a Patriot's preamble is fine
    out, faults = parse([stream[:50], stream[50:51], stream[51:]])
    assert [(r.station, r.frame) for r in out] == [(1, 10), (3, 10), (3, 11)]
    assert faults["truncated_record"] == 1
    assert faults["bad_header"] >= 3  # LY stray, size 12, station 17
    assert faults["device_error"] == 1 and faults["implausible_record"] == 1
    assert faults["garbage"] > 0


def make_liberty(host, port: str, sink: Sink, **options):
    return host.get("tracker", "polhemus-liberty").create(
        {"port": port, "sensors": SENSORS, **options}, sink.ctx)


H0 = 10**13


class Fed:
    """The plugin as its setup leaves it, fed records by hand at chosen read times."""

    def __init__(self, host, rate_hz: float = 240.0, **options) -> None:
        self.sink = Sink()
        self.rate_hz = rate_hz
        self.dev = make_liberty(host, "/dev/null", self.sink, frame_rate_hz=rate_hz, **options)
        self.dev._parser = LibertyParser(self.dev.fault)

    def frame_ns(self, frame: int) -> int:
        """The true host time of a frame."""
        return H0 + round(frame * 1e9 / self.rate_hz)

    def read(self, data: bytes, t_ns: int) -> None:
        for r in self.dev._parser.feed(data, t_ns):
            self.dev._record(r)

    def frames(self, frames, stations=(1, 2, 3), corrupt=None, late_ns: int = 300_000):
        """Each frame read `late_ns` after it was measured; `corrupt` gives the wire frame."""
        for f in frames:
            wire = [record(s, corrupt(f, s) if corrupt else f) for s in stations]
            self.read(b"".join(wire), self.frame_ns(f) + late_ns)

    def count(self) -> Counter:
        return Counter(s.sensor for s in self.sink.samples)

    def worst_error_ns(self, frames: range) -> int:
        return max(abs(s.t_ns - self.frame_ns(s.frame)) for s in self.sink.samples
                   if s.frame in frames)


@pytest.mark.parametrize("flip", [1 << 20, 1 << 12, 1 << 5],
                         ids=["ahead", "behind", "ahead-by-0.13-s"])
def test_a_corrupted_frame_count_is_skipped_and_the_stream_goes_on(host, flip):
    fed = Fed(host)
    bad, n = 20 * 240, 40 * 240  # bit 12 of frame 4800 is set: 4096 frames behind
    fed.frames(range(n), corrupt=lambda f, s: f ^ flip if (f, s) == (bad, 1) else f)
    assert fed.count() == {"thumb_tip": n - 1, "index_tip": n, "wrist": n}
    assert fed.dev.clock.fit.ready and fed.worst_error_ns(range(bad, n)) <= 300_000
    stats = fed.dev.stats
    assert stats["implausible_counter"] == 1 and stats["frames"] == n
    assert not {"repeated_frame", "dropped_frames", "counter_restart"} & set(stats), stats


def test_a_corrupted_first_frame_count_is_outvoted(host):
    fed = Fed(host)
    n = 10 * 240
    fed.frames(range(n), corrupt=lambda f, s: f ^ (1 << 20) if (f, s) == (0, 1) else f)
    # Nothing to judge the very first record by: it is emitted, index_tip's frame 0 is not.
    assert fed.count() == {"thumb_tip": n, "index_tip": n - 1, "wrist": n}
    assert fed.dev.clock.fit.ready and fed.worst_error_ns(range(1, n)) <= 300_000
    stats = fed.dev.stats
    assert stats["counter_restart"] == 1 and stats["implausible_counter"] == 1
    assert "repeated_frame" not in stats


def test_real_gaps_are_dropped_frames_not_faults(host):
    fed = Fed(host, rate_hz=60.0)  # a Patriot
    fed.frames(range(0, 600))
    fed.frames(range(700, 1200))  # 100 frames lost on the way
    # The reader stalls: 3 s of frames come late, in one read, and none is lost.
    stall = b"".join(record(s, f) for f in range(1200, 1380) for s in (1, 2, 3))
    fed.read(stall, fed.frame_ns(1380) + 400_000_000)
    fed.frames(range(1380, 1500))
    assert fed.dev.stats["dropped_frames"] == 100
    assert not {"implausible_counter", "counter_restart", "repeated_frame"} & set(fed.dev.stats)
    assert fed.count() == {name: 1400 for name in SENSORS.values()}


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
    for bad in ("0A", "17", "0"):
        with pytest.raises(PluginError, match=f"sensors key '{bad}' is not a station number"):
            make_liberty(host, "/dev/null", Sink(), sensors={bad: "wrist"})
    with pytest.raises(PluginError, match="'01' names sensor 1 again"):
        make_liberty(host, "/dev/null", Sink(), sensors={"1": "wrist", "01": "thumb_tip"})


def test_sensor_names_must_be_keypoints_and_keys_may_be_padded(host):
    """"01" passed the check but never matched station 1; "thumbtip" or 3 recorded a
    session whose EM reference lined up with nothing."""
    dev = make_liberty(host, "/dev/null", Sink(), sensors={"01": "thumb_tip", "2": "wrist"})
    assert dev.sensors == {"1": "thumb_tip", "2": "wrist"}
    for bad in ("thumbtip", 3, ["wrist"]):
        with pytest.raises(PluginError, match=r"sensors '1' = .* is not a keypoint name"):
            make_liberty(host, "/dev/null", Sink(), sensors={"1": bad})


def test_a_station_not_in_sensors_keeps_its_number(host):
    fed = Fed(host)
    fed.frames(range(10), stations=(1, 2, 3, 4))
    assert fed.count() == {"thumb_tip": 10, "index_tip": 10, "wrist": 10, "4": 10}
    assert not {"bad_header", "garbage"} & set(fed.dev.stats)


def test_a_tracker_counting_at_another_rate_than_configured_is_a_fault(host):
    """A Patriot counts 60 frames a second; configured at the Liberty's 240 its samples were
    stamped seconds early until the fit was ready, and nothing said so."""
    fed = Fed(host)  # frame_rate_hz = 240
    fed.rate_hz = 60.0  # what the device really does
    fed.frames(range(60 * 30))  # the fit is ready after a few device seconds: 4x longer here
    assert fed.dev.stats.get("clock_rate") == 1
    fed_right = Fed(host)
    fed_right.frames(range(240 * 12))
    assert "clock_rate" not in fed_right.dev.stats


def test_a_young_fits_drift_is_no_rate_fault(host):
    """Judged against the 1000 ppm plausibility bound, a right rate option was called wrong
    whenever the four-second fit read a few thousand ppm (slow replies)."""
    fed = Fed(host)
    fed.rate_hz = 240.0 * 1.005  # 5000 ppm: far beyond any crystal, far short of a wrong option
    fed.frames(range(240 * 12))
    assert "clock_rate" not in fed.dev.stats
