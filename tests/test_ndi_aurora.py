"""ndi-aurora against the Aurora emulator, through a pseudo-terminal."""

from __future__ import annotations

import math
import statistics
import struct
import time

import pytest
import serial

from edge_agent.types import PluginError
from edge_agent_plugins import ndi_aurora
from edge_agent_plugins.ndi_aurora import (FLAG_MISSING, FLAG_OUT_OF_VOLUME, crc16,
                                           frame_command, parse_bx)
from hil_mocks.aurora import Aurora
from hil_mocks.pty_link import PtyLink
from serial_sink import Sink, wait_for

SENSORS = {"0A": "thumb_tip", "0B": "index_tip", "0C": "wrist"}
HANDLE_OF = {v: k for k, v in SENSORS.items()}


def make_aurora(host, port: str, sink: Sink, **options):
    return host.get("tracker", "ndi-aurora").create(
        {"port": port, "sensors": SENSORS, **options}, sink.ctx)


def test_crc16_arc_vectors_and_framing():
    assert f"{crc16(b'INIT:'):04X}" == "E3A5"
    assert f"{crc16(b'OKAY'):04X}" == "A896"
    assert f"{crc16(b'RESET'):04X}" == "BE6F"
    block = b"\x01\x0a\x02\x00\x00"
    assert crc16(block + struct.pack("<H", crc16(block))) == 0
    assert frame_command("INIT:") == b"INIT:E3A5\r"
    assert frame_command("VER 4") == b"VER 4\r"  # a space instead of ':' means no CRC


def test_parse_bx_valid_missing_disabled_and_bad_lengths():
    valid = bytes([0x0A, 0x01]) + struct.pack("<8f", 1, 0, 0, 0, 10.5, -2.0, 300.25, 0.1) \
        + struct.pack("<II", 0x31, 77)
    missing = bytes([0x0B, 0x02]) + struct.pack("<II", 0x71, 77)
    disabled = bytes([0x0C, 0x04])
    body = bytes([3]) + valid + missing + disabled + struct.pack("<H", 0)
    handles, system = parse_bx(body)
    assert system == 0
    assert handles[0][:2] == (0x0A, 1) and handles[0][2][4:7] == (10.5, -2.0, 300.25)
    assert handles[0][3:] == (0x31, 77)
    assert handles[1] == (0x0B, 2, None, 0x71, 77)
    assert handles[2] == (0x0C, 4, None, None, None)
    with pytest.raises(ValueError):
        parse_bx(body[:-3])
    with pytest.raises(ValueError):
        parse_bx(body + b"\x00")


def test_emulator_error_replies():
    with Aurora() as emu:
        ser = serial.Serial(emu.port, 9600, timeout=1)
        try:
            def ask(raw: bytes) -> bytes:
                ser.write(raw)
                return ser.read_until(b"\r")

            assert ask(b"INIT:0000\r").startswith(b"ERROR04")  # bad CRC
            assert ask(frame_command("FOO:")).startswith(b"ERROR01")
            assert ask(frame_command("BX:0801")).startswith(b"ERROR0C")  # not tracking
            assert ask(frame_command("PINIT:0F")).startswith(b"ERROR2B")
            assert ask(frame_command("INIT:")) == b"OKAYA896\r"
        finally:
            ser.close()


def test_tracking_session_rate_positions_and_timing(host):
    sink = Sink()
    # The frame counter starts just below 2**32, so it wraps a second into the test.
    with Aurora(drift_ppm=60, frame0=2**32 - 40) as emu:
        dev = make_aurora(host, emu.port, sink)
        dev.start()
        try:
            time.sleep(5.0)
        finally:
            dev.close()
    setup = [c.split(":")[0] for _, c in emu.commands if not c.startswith("BX")]
    assert setup == ["INIT", "COMM", "PHSR", "PINIT", "PINIT", "PINIT", "PHSR", "PENA", "PENA",
                     "PENA", "PHSR", "TSTART", "TSTOP", "COMM"]
    assert emu.mode == "setup" and emu.baud == 9600  # left as a powered-up unit would be
    frames = sorted({s.frame for s in sink.samples})
    assert frames[-1] > 2**32 > frames[0]
    gaps = [(b - a, a - frames[0]) for a, b in zip(frames, frames[1:]) if b - a > 1]
    assert len(frames) >= 0.98 * (frames[-1] - frames[0] + 1), (gaps, dev.stats)
    assert len(frames) >= 0.98 * 5.0 * 40 - 8  # at the emulated rate, start-up aside
    assert {s.sensor for s in sink.samples} == set(SENSORS.values())
    errors_ms = []
    for s in sink.samples:
        assert (s.x_mm, s.y_mm, s.z_mm, s.qw, s.qx, s.qy, s.qz) == emu.pose(s.frame,
                                                                             HANDLE_OF[s.sensor])
        assert s.flags & FLAG_MISSING == 0
        if s.frame >= frames[0] + 40:  # after the first second, the fit has data
            errors_ms.append(abs(s.t_ns - emu.frame_time_ns(s.frame)) / 1e6)
    assert max(errors_ms) < 2.0 and statistics.median(errors_ms) < 1.0
    assert len(sink.pairs) == len(frames) and not sink.kinds("error")
    assert not {"crc_error", "garbage", "missed_frames"} & set(dev.stats)


def test_missing_tools_out_of_volume_and_corrupt_replies(host):
    sink = Sink()
    with Aurora() as emu:
        # A fast line leaves room in each frame, so only the corrupted replies can lose one.
        dev = make_aurora(host, emu.port, sink, baudrate=921600)
        dev.start()
        try:
            emu.set_missing("0B")
            emu.set_out_of_volume("0C")
            time.sleep(0.5)
            emu.corrupt_next(3)
            time.sleep(1.0)
        finally:
            dev.close()
    assert dev.stats["crc_error"] == 3
    corrupted = {s.frame for s in emu.served if s.corrupted}
    missing = [s for s in sink.samples if s.sensor == "index_tip" and s.flags & FLAG_MISSING]
    assert len(missing) > 20 and all(math.isnan(s.x_mm) for s in missing)
    oov = [s for s in sink.samples if s.sensor == "wrist" and s.flags & FLAG_OUT_OF_VOLUME]
    assert len(oov) > 20
    # BX:0801 asks for out-of-volume transforms too, so those still carry positions.
    assert all(s.x_mm == emu.pose(s.frame, "0C")[0] for s in oov)
    frames = sorted({s.frame for s in sink.samples})
    # A frame whose reply was corrupted is skipped unless a later poll served it again.
    got = set(frames)
    lost = [f for f in range(frames[0], frames[-1] + 1) if f not in got]
    assert dev.stats.get("missed_frames", 0) == len(lost)
    assert set(lost) <= corrupted
    assert not sink.kinds("error")


def test_unit_left_tracking_at_the_fast_rate_is_recovered(host):
    sink = Sink()
    with Aurora(start_baud=115200, start_tracking=True) as emu:
        dev = make_aurora(host, emu.port, sink)
        dev.start()
        try:
            assert wait_for(lambda: len(sink.samples) > 30, 3)
        finally:
            dev.close()
    names = [c.split(":")[0] for _, c in emu.commands]
    # INIT at 9600 is noise to a unit at 115200; at 115200 it is invalid while tracking.
    assert names[:3] == ["INIT", "TSTOP", "INIT"] and emu.counts["noise_bytes"] > 0


def test_break_fallback_resets_a_unit_at_an_unknown_rate(host, monkeypatch):
    sink = Sink()
    with Aurora(start_baud=57600) as emu:
        # A pty cannot carry a break; the emulator is told where the agent sends one.
        monkeypatch.setattr(serial.Serial, "send_break",
                            lambda self, duration=0.25: emu.line_break())
        dev = make_aurora(host, emu.port, sink)
        dev.start()
        try:
            assert wait_for(lambda: len(sink.samples) > 10, 3)
        finally:
            dev.close()
    assert emu.counts["resets"] == 1


def test_no_device_fails_at_start_with_a_clear_message(host, monkeypatch):
    monkeypatch.setattr(ndi_aurora, "RESET_TIMEOUT_S", 0.3)
    with PtyLink() as link:
        dev = make_aurora(host, link.port, Sink())
        with pytest.raises(PluginError, match="no NDI device answered"):
            dev.start()


def test_unplug_gives_one_error_and_tracking_resumes(host):
    sink = Sink()
    with Aurora() as emu:
        dev = make_aurora(host, emu.port, sink, reconnect_max_s=0.5)
        dev.start()
        try:
            assert wait_for(lambda: len(sink.samples) > 30, 3)
            emu.unplug()
            assert wait_for(lambda: sink.kinds("error"), 3)
            time.sleep(0.8)
            n = len(sink.samples)
            emu.replug()  # the unit kept power: still at 115200 and tracking
            assert wait_for(lambda: len(sink.samples) > n + 30, 6)
        finally:
            dev.close()
    errors = sink.kinds("error")
    assert len(errors) == 1 and errors[0].detail.startswith(emu.port)
    assert dev.stats["reconnects"] == 1


def test_bad_baudrate_is_a_clear_error(host):
    with pytest.raises(PluginError, match="baudrate 12345"):
        make_aurora(host, "/dev/null", Sink(), baudrate=12345)


def test_a_byte_lost_from_one_reply_costs_a_few_frames_not_a_second(host):
    """After a valid header the body was awaited for the whole reply timeout (1 s): BX returns
    only the newest frame, so 43 frames were lost to one dropped byte."""
    sink = Sink()
    with Aurora(tools=tuple(SENSORS)) as emu:
        queue_reply = emu._queue_reply
        state = {"drop": False}

        def lose_a_byte(at_ns, payload, **kwargs):
            if state["drop"] and payload[:2] == b"\xc4\xa5":  # a BX reply
                payload, state["drop"] = payload[:40] + payload[41:], False
            return queue_reply(at_ns, payload, **kwargs)

        emu._queue_reply = lose_a_byte
        dev = make_aurora(host, emu.port, sink)
        dev.start()
        try:
            time.sleep(1.5)
            state["drop"] = True
            time.sleep(2.0)
        finally:
            dev.close()
    assert dev.stats.get("truncated_reply", 0) + dev.stats.get("crc_error", 0) >= 1
    frames = sorted({s.frame for s in sink.samples})
    assert max(b - a for a, b in zip(frames, frames[1:])) <= 8  # 40 Hz: at most 0.2 s lost


def test_one_implausible_frame_number_is_dropped_and_tracking_goes_on(host):
    """A frame number with one bit flipped was faulted, yet became the newest frame: every
    reply after it was dropped as a repeat."""
    sink = Sink()
    dev = make_aurora(host, "/dev/null", sink, sensors={"0A": "wrist"})
    pose = (1.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 0.1)
    t0_ns = 10**12
    for f in range(400):
        frame = f ^ (1 << 20) if f == 200 else f
        dev._samples([(0x0A, 1, pose, 0, frame)], t0_ns + f * 25_000_000 + 1_000_000)
    assert dev.stats["implausible_counter"] == 1
    assert [s.frame for s in sink.samples] == [f for f in range(400) if f != 200]


def test_sensor_keys_are_port_handles_in_hex(host):
    """"a" passed and never matched handle 0A; "zz" passed and matched nothing."""
    dev = make_aurora(host, "/dev/null", Sink(), sensors={"a": "wrist", "0B": "thumb_tip"})
    assert dev.sensors == {"0A": "wrist", "0B": "thumb_tip"}
    for bad in ("zz", "100", "0"):
        with pytest.raises(PluginError, match=f"sensors key '{bad}' is not a port handle"):
            make_aurora(host, "/dev/null", Sink(), sensors={bad: "wrist"})
