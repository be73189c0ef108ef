"""The `depthai` source against one scenario through two emulations: the pure-Python fake and
real depthai in host-only mode. The same checks run on both (the contract), so the fake cannot
quietly drift from depthai's semantics; `hil` tests run the real device on a clinic box."""

from __future__ import annotations

import os
import threading
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

from edge_agent.types import DeviceLost, PluginContext, PluginError
from edge_agent_plugins import depthai_source as ds
from hil_mocks.fake_oak import (FakeOakPipeline, ReplayOakPipeline, Scenario, ScenarioDevice,
                                Segment, decode_seq)

KINDS = ["fake", "replay"]


def _opts(**over):
    opts = {k: o.default for k, o in ds.OPTIONS.items()}
    opts.update(width=64, height=48)
    opts.update(over)
    return opts


class Pairs:
    def __init__(self):
        self.pairs = []

    def __call__(self, pair):
        self.pairs.append(pair)


def _source(kind, scenario, pairs=None, *, queue_size=8, blocking=True, **opts):
    if kind == "replay":
        pytest.importorskip("depthai")
    device = ScenarioDevice(scenario)
    cls = {"fake": FakeOakPipeline, "replay": ReplayOakPipeline}[kind]
    made = []

    def factory():
        made.append(cls(device, queue_size=queue_size, blocking=blocking))
        return made[-1]

    ctx = PluginContext(config_dir=Path("."), data_dir=Path("."),
                        emit_clock_pair=pairs or (lambda p: None))
    src = ds.DepthAISource(_opts(depth=scenario.depth, queue_size=queue_size, **opts), ctx, factory)
    return src, made


def _read_until_lost(src, timeout_s=0.1, limit_s=10.0):
    frames, nones = [], 0
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        try:
            f = src.read(timeout_s)
        except DeviceLost:
            return frames, nones
        if f is None:
            nones += 1
        else:
            frames.append(f)
    raise AssertionError("the emulated device never went away")


SCENARIO = Scenario(
    segments=(Segment(40, dropped={5, 6, 20}, stalls_s={10: 0.25}, end="disconnect"),
              Segment(25, dropped={3}, absent_opens=1, end="idle")),
    depth=True, jitter_us=900, drift_ppm=80.0)


@pytest.mark.parametrize("kind", KINDS)
def test_contract_timestamps_seq_drops_disconnect_and_reconnect(kind):
    pairs = Pairs()
    src, made = _source(kind, SCENARIO, pairs)
    src.open()
    frames, nones = _read_until_lost(src)
    expected = SCENARIO.frames(0)
    assert [f.seq for f in frames] == [e.seq for e in expected]
    assert [f.t_ns for f in frames] == [e.t_ns for e in expected]
    assert [f.device_t_ns for f in frames] == [e.device_t_ns for e in expected]
    assert [decode_seq(f.image) for f in frames] == [e.seq for e in expected]
    assert [int(f.depth_mm[0, -1]) for f in frames] == [600 + e.seq % 100 for e in expected]
    assert all(f.depth_mm[0, 0] == 0 for f in frames)  # the scenario's invalid band
    assert src.n_dropped == SCENARIO.expected_drops(0) == 3
    assert nones >= 1  # the 0.25 s stall outlasts a 0.1 s read
    assert frames[0].image.shape == (48, 64, 3) and frames[0].image.dtype == np.uint8
    np.testing.assert_allclose(frames[0].intrinsics, SCENARIO.K, rtol=1e-6)
    assert src.info()["intrinsics_from"] == "frame"
    # raw (device, host-arrival) pairs, one per frame, host side read after the frame existed
    assert [p.device_t for p in pairs.pairs] == [float(e.device_t_ns) for e in expected]
    assert all(p.clock == "depthai:FAKE-OAK-0001" for p in pairs.pairs)

    with pytest.raises(PluginError, match="No available devices; devices found: none"):
        src.open()  # still unplugged: the recorder retries with backoff
    src.open()
    second = []
    while (f := src.read(0.3)) is not None:
        second.append(f)
    expected = SCENARIO.frames(1)
    assert [(f.seq, f.t_ns, f.device_t_ns) for f in second] == \
        [(e.seq, e.t_ns, e.device_t_ns) for e in expected]
    health = src.health()
    assert health.n_frames == len(frames) + len(second)
    assert health.n_dropped == 3 + SCENARIO.expected_drops(1) == 4
    assert 0 <= health.last_frame_age_s < 5
    assert health.fps == pytest.approx(60.0 * 24 / 25, rel=0.02)  # one gap in the window
    assert src.info()["pipeline"] == kind
    src.close()
    assert len(made) == 3 and not made[-1].is_running()


@pytest.mark.parametrize("kind", KINDS)
def test_contract_nv12_colour_only(kind):
    sc = Scenario(segments=(Segment(12, dropped={4}, end="disconnect"),), frame_type="NV12",
                  width=96, height=64)
    src, _ = _source(kind, sc, width=96, height=64)
    src.open()
    frames, _ = _read_until_lost(src)
    assert [f.seq for f in frames] == [e.seq for e in sc.frames(0)]
    assert all(f.image.shape == (64, 96, 3) and f.depth_mm is None for f in frames)
    # NV12 is lossy but must still look like the scenario image
    diff = np.abs(frames[0].image.astype(int) - sc.image(sc.frames(0)[0]).astype(int))
    assert np.median(diff) < 12
    assert src.n_dropped == 1


@pytest.mark.parametrize("kind", KINDS)
def test_contract_full_nonblocking_queue_drops_oldest_and_counts_it(kind):
    sc = Scenario(segments=(Segment(10, stalls_s={1: 0.2}, end="idle"),))
    src, made = _source(kind, sc, queue_size=4, blocking=False)
    src.open()
    first = src.read(2.0)
    assert first is not None and first.seq == 0
    assert made[-1].finished.wait(5.0)
    time.sleep(0.05)  # the replay's host queue is fed by another thread
    rest = []
    while (f := src.read(0.2)) is not None:
        rest.append(f.seq)
    assert rest == [6, 7, 8, 9]
    assert src.n_dropped == 5
    src.close()


def test_clock_offset_is_measured_and_corrected():
    offset_ns = 5_000_000

    class SkewedClock(FakeOakPipeline):
        def clock_now(self):
            return timedelta(microseconds=(time.monotonic_ns() + offset_ns) // 1000)

    sc = Scenario(segments=(Segment(3, end="disconnect"),))
    device = ScenarioDevice(sc)
    ctx = PluginContext(config_dir=Path("."), data_dir=Path("."))
    src = ds.DepthAISource(_opts(), ctx, lambda: SkewedClock(device))
    src.open()
    frames, _ = _read_until_lost(src)
    assert src.info()["clock_offset_ns"] == pytest.approx(offset_ns, abs=300_000)
    for f, e in zip(frames, sc.frames(0)):
        assert f.t_ns == pytest.approx(e.t_ns - offset_ns, abs=300_000)


def test_real_depthai_clock_is_monotonic_ns():
    dai = pytest.importorskip("depthai")
    before = time.monotonic_ns()
    now = ds.td_ns(dai.Clock.now())
    after = time.monotonic_ns()
    assert before - 1_000_000 <= now <= after + 1_000_000
    pipe = ReplayOakPipeline(ScenarioDevice(Scenario()))
    assert ds.DepthAISource._measure_clock_offset(pipe) == 0


def test_td_ns_is_exact():
    assert ds.td_ns(timedelta(days=1, seconds=2, microseconds=3)) == 86_402_000_003_000


def test_no_device_is_a_clear_error_within_15_s(monkeypatch):
    dai = pytest.importorskip("depthai")
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK is attached; this checks the no-device path")
    ctx = PluginContext(config_dir=Path("."), data_dir=Path("."))
    monkeypatch.delenv("DEPTHAI_SEARCH_TIMEOUT", raising=False)
    src = ds._factory(_opts(search_timeout_s=0.5), ctx)
    t0 = time.monotonic()
    with pytest.raises(PluginError) as err:
        src.open()
    assert time.monotonic() - t0 < 15
    assert "depthai: cannot open any OAK device" in str(err.value)
    assert "devices found: none" in str(err.value)
    assert os.environ["DEPTHAI_SEARCH_TIMEOUT"] == "500"


def test_open_that_hangs_is_cut_off_and_released_when_it_comes_up():
    stopped = threading.Event()

    class Hangs(FakeOakPipeline):
        def start(self):
            time.sleep(1.0)

        def stop(self):
            stopped.set()

    device = ScenarioDevice(Scenario())
    ctx = PluginContext(config_dir=Path("."), data_dir=Path("."))
    src = ds.DepthAISource(_opts(open_timeout_s=0.3), ctx, lambda: Hangs(device))
    t0 = time.monotonic()
    with pytest.raises(PluginError, match="did not start within 0.3 s"):
        src.open()
    assert time.monotonic() - t0 < 1.0 and not stopped.is_set()
    assert stopped.wait(3.0)  # the device came up after all: it is not left claimed


def test_read_before_open_is_an_error():
    src = ds.DepthAISource(_opts(), PluginContext(config_dir=Path("."), data_dir=Path(".")),
                           lambda: None)
    with pytest.raises(PluginError, match="before open"):
        src.read(0.1)


@pytest.mark.parametrize("bad, message", [
    ({"fps": 0}, "fps must be positive"), 
    ({"width": 0}, "width must be positive"),
])
def test_bad_options_are_plugin_errors(bad, message):
    with pytest.raises(PluginError, match=message):
        ds._factory(_opts(**bad), PluginContext(config_dir=Path("."), data_dir=Path(".")))


def test_socket_and_emulation_are_enumerated_options():
    assert "socket must be one of 'CAM_A'" in ds.OPTIONS["socket"].problem("socket", "CAM_Z")
    assert "emulate must be one of" in ds.OPTIONS["emulate"].problem("emulate", "sim")


def test_registered_unavailable_without_depthai(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "depthai" else real(name, *a))
    seen = {}
    ds.register_sources(lambda name, factory, **kw: seen.update({name: kw}))
    assert "pip install 'edge-agent[depthai]'" in seen["depthai"]["unavailable"]


def test_emulated_source_through_the_plugin_host_streams_in_real_time(host):
    provider = host.get("source", "depthai")
    if not provider.available:
        pytest.skip(provider.unavailable)
    src = provider.create({"emulate": "fake", "width": 160, "height": 120, "depth": True},
                          PluginContext(config_dir=Path("."), data_dir=Path(".")))
    src.open()
    try:
        frames = [f for f in (src.read(0.5) for _ in range(20)) if f is not None]
    finally:
        src.close()
    assert len(frames) == 20
    assert all(f.depth_mm.shape == (120, 160) for f in frames)
    now = time.monotonic_ns()
    assert 0 < now - frames[-1].t_ns < 1_000_000_000  # bound to the real host clock
    assert src.health().fps == pytest.approx(60, rel=0.05)
    assert src.health().n_dropped == 0


# -- on a clinic box --------------------------------------------------------------------------


@pytest.mark.hil
def test_hil_real_oak_streams_on_the_host_clock():
    """EDGE_AGENT_HIL_OAK = device id, or 'any'; EDGE_AGENT_HIL_OAK_DEPTH=1 adds stereo."""
    want = os.environ.get("EDGE_AGENT_HIL_OAK")
    if not want:
        pytest.skip("set EDGE_AGENT_HIL_OAK to an OAK device id or 'any'")
    pytest.importorskip("depthai")
    depth = os.environ.get("EDGE_AGENT_HIL_OAK_DEPTH") == "1"
    opts = _opts(device="" if want == "any" else want, width=1280, height=720, fps=30.0,
                 depth=depth)
    src = ds._factory(opts, PluginContext(config_dir=Path("."), data_dir=Path(".")))
    src.open()
    try:
        frames = []
        deadline = time.monotonic() + 15
        while len(frames) < 90 and time.monotonic() < deadline:
            f = src.read(1.0)
            if f is not None:
                frames.append((f, time.monotonic_ns()))
    finally:
        src.close()
    assert len(frames) == 90
    for f, read_ns in frames:
        assert f.image.shape == (720, 1280, 3)
        assert 0 < read_ns - f.t_ns < 200_000_000  # stamped at capture, shortly before the read
        if depth:
            assert f.depth_mm is not None and f.depth_mm.shape == (720, 1280)
    seqs = [f.seq for f, _ in frames]
    assert seqs == sorted(seqs)
    assert src.health().fps == pytest.approx(30, rel=0.1)
    assert src.info()["K"] is not None
