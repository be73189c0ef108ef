"""Camera sources under load: does the agent drop frames, and what does a frame cost it?

For each source (`v4l2`, `depthai`) its emulated camera streams the synthetic marker-glove
scene at 60 fps in real time (`hil_mocks.fake_oak`, frames pre-rendered by
`hil_mocks.synthetic_scene` so the camera itself costs almost nothing). Three runs per source,
in this one process:

* bare loop (baseline): the emulated camera's own output consumed directly — the V4L2 fake
  backend's `read()`, or the OAK fake's `MessageQueue.get()` + `getCvFrame()` — no agent code;
* source only: the source plugin's `read()` with nothing behind it (its own bookkeeping);
* agent: the real `Recorder` recording one trial from the source plugin → `color-markers` →
  `marker-depth` → the store (frames, keypoints and points3d rows) plus the trial video; the
  latency is taken when the 3D points are handed back, just before they are stored.

Printed per source: frames expected/got, drops seen by the agent (the source's own count and
the seq gaps a recorder would count; the camera drops nothing, so every drop is the agent's),
capture→3D points latency (p50/p99) against the bare loop's capture→in-hand latency, the
per-frame overhead (difference of medians), and CPU time per frame for both, as ratios.

    python benchmarks/bench_sources.py            # 60 s per run (6 runs)
    python benchmarks/bench_sources.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from datetime import timedelta
from pathlib import Path

import numpy as np

from edge_agent import config as config_mod
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import default_host
from edge_agent.recorder import Recorder
from edge_agent.store import Store
from edge_agent.types import PluginContext
from edge_agent_plugins import depthai_source as ds
from edge_agent_plugins import v4l2_source as vs
from hil_mocks import synthetic_scene
from hil_mocks.fake_oak import FakeOakPipeline, Scenario, ScenarioDevice, Segment


def prerender(width: int, height: int, n: int, fps: float) -> list[np.ndarray]:
    """`n` consecutive frames of a reach, looped by the emulated camera."""
    scene = synthetic_scene.Scenario(n_trials=1)
    t0 = scene.trials[0].go_s + scene.trials[0].reaction_s
    return [scene.render(t0 + i / fps, width, height) for i in range(n)]


def camera(width: int, height: int, fps: float, images: list[np.ndarray]) -> ScenarioDevice:
    scenario = Scenario(segments=(Segment(n_frames=10**9, end="idle"),), width=width,
                        height=height, fps=fps, host_t0_ns=None, realtime=True)
    return ScenarioDevice(scenario, images=lambda f: images[f.index % len(images)])


def percentile_ms(values: list[int], q: float) -> float:
    return float(np.percentile(values, q)) / 1e6 if values else float("nan")


class Run:
    def __init__(self) -> None:
        self.latency_ns: list[int] = []
        self.seqs: list[int] = []
        self.cpu_s = 0.0
        self.extra: dict = {}

    @property
    def seq_gaps(self) -> int:
        return int(sum(b - a - 1 for a, b in zip(self.seqs, self.seqs[1:]) if b > a + 1))


def bare_loop(kind: str, device: ScenarioDevice, cfg: vs.CaptureConfig, seconds: float) -> Run:
    run = Run()
    end = time.monotonic() + seconds
    cpu0 = time.process_time()
    if kind == "v4l2":
        backend = vs.FakeBackend(device)
        backend.open(cfg)
        while time.monotonic() < end:
            cap = backend.read()
            if cap is not None:
                run.latency_ns.append(time.monotonic_ns() - cap.t_buf_ns)
                run.seqs.append(len(run.seqs))
        backend.close()
    else:
        pipe = FakeOakPipeline(device, queue_size=8, blocking=False)
        pipe.start()
        while time.monotonic() < end:
            msg = pipe.queue.get(timedelta(seconds=0.5))
            if msg is not None:
                msg.getCvFrame()
                run.latency_ns.append(time.monotonic_ns() - ds.td_ns(msg.getTimestamp()))
                run.seqs.append(msg.getSequenceNum())
        pipe.stop()
    run.cpu_s = time.process_time() - cpu0
    return run


def make_source(kind: str, device: ScenarioDevice, opts: dict, ctx: PluginContext):
    if kind == "v4l2":
        return vs.V4L2Source(opts, ctx, lambda: vs.FakeBackend(device),
                             resolve=lambda d: ("/dev/video-bench", None))
    return ds.DepthAISource(opts, ctx, lambda: FakeOakPipeline(device, blocking=False))


def source_loop(kind: str, device: ScenarioDevice, opts: dict, workdir: Path,
                seconds: float) -> Run:
    """The source plugin alone: what its own bookkeeping adds to the bare loop."""
    source = make_source(kind, device, opts, PluginContext(config_dir=workdir, data_dir=workdir))
    run = Run()
    source.open()
    end = time.monotonic() + seconds
    cpu0 = time.process_time()
    while time.monotonic() < end:
        frame = source.read(0.5)
        if frame is not None:
            captured_ns = frame.device_t_ns if kind == "v4l2" else frame.t_ns
            run.latency_ns.append(time.monotonic_ns() - captured_ns)
            run.seqs.append(frame.seq)
    run.cpu_s = time.process_time() - cpu0
    run.extra = {"source_dropped": source.health().n_dropped}
    source.close()
    return run


class _BenchPlugins:
    """The emulated camera as a source plugin and marker-depth with a stopwatch, so the agent
    run is the real `Recorder` (capture thread, inbox, writer, video), not a copy of it."""

    def __init__(self) -> None:
        self.make_source = None
        self.latency_ns: list[int] = []
        self.n_points = 0
        self.kind = "v4l2"

    @hookimpl
    def register_sources(self, register):
        register("bench-camera", lambda options, ctx: self.make_source(ctx))

    @hookimpl
    def register_estimators(self, register):
        plugins = self

        class Timed:
            def __init__(self, options, ctx):
                self.inner = marker_depth.create(options, ctx)

            def estimate(self, kps, frame):
                pts = self.inner.estimate(kps, frame)
                captured_ns = frame.device_t_ns if plugins.kind == "v4l2" else frame.t_ns
                plugins.latency_ns.append(time.monotonic_ns() - captured_ns)
                plugins.n_points += len(pts.points)
                return pts

        marker_depth = HOST.get("estimator", "marker-depth")
        register("timed-marker-depth", Timed, options=marker_depth.options,
                 requires=marker_depth.requires)


HOST = default_host()
BENCH = _BenchPlugins()
HOST.add(BENCH, name="bench-sources", origin="benchmark")


def agent_loop(kind: str, device: ScenarioDevice, opts: dict, workdir: Path,
               seconds: float) -> Run:
    """The whole agent: the `Recorder` records one trial of `seconds` from the source."""
    BENCH.kind, BENCH.latency_ns, BENCH.n_points = kind, [], 0
    BENCH.make_source = lambda ctx: make_source(kind, device, opts, ctx)
    cfg = config_mod.parse({
        "store": {"path": str(workdir / f"{kind}.db")},
        "source": {"plugin": "bench-camera"},
        "detector": {"plugin": "color-markers"},
        "estimator": {"plugin": "timed-marker-depth", "calibration": str(workdir / "camera.json")},
        "session": {"subject": "bench", "trials": 1, "trial_duration_s": seconds,
                    "pre_roll_s": 0.0},
    }, HOST, base_dir=workdir)
    rec = Recorder(cfg, HOST, workdir=workdir, go_schedule_ns=[time.monotonic_ns() + int(0.5e9)])
    cpu0 = time.process_time()
    (trial,) = rec.run()
    run = Run()
    run.cpu_s = time.process_time() - cpu0
    run.latency_ns = BENCH.latency_ns
    with Store(cfg.store_path) as store:
        run.seqs = [f["seq"] for f in store.frames(trial.id)]
    health = rec.source.health()
    run.extra = {"source_dropped": health.n_dropped, "stored_frames": trial.n_frames,
                 "points_per_frame": BENCH.n_points / max(len(run.seqs), 1), "fps": health.fps}
    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each run")
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--sources", default="v4l2,depthai")
    ap.add_argument("--json", action="store_true", help="also print one JSON summary line")
    args = ap.parse_args(argv)
    kinds = [k.strip() for k in args.sources.split(",") if k.strip()]
    images = prerender(args.width, args.height, int(2 * args.fps), args.fps)
    expected = int(args.seconds * args.fps)
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-sources-") as tmp:
        workdir = Path(tmp)
        cal = synthetic_scene.Scenario(n_trials=1).camera_calibration(args.width, args.height)
        (workdir / "camera.json").write_text(json.dumps(cal))
        for kind in kinds:
            cfg = vs.CaptureConfig("/dev/video-bench", "MJPG", args.width, args.height, args.fps, 2)
            bare = bare_loop(kind, camera(args.width, args.height, args.fps, images), cfg,
                             args.seconds)
            module = vs if kind == "v4l2" else ds
            opts = {k: o.default for k, o in module.OPTIONS.items()}
            opts.update(width=args.width, height=args.height, fps=args.fps)
            alone = source_loop(kind, camera(args.width, args.height, args.fps, images), opts,
                                workdir, args.seconds)
            agent = agent_loop(kind, camera(args.width, args.height, args.fps, images), opts,
                               workdir, args.seconds)
            b50, a50 = percentile_ms(bare.latency_ns, 50), percentile_ms(agent.latency_ns, 50)
            b_cpu = bare.cpu_s / max(len(bare.seqs), 1) * 1e3
            a_cpu = agent.cpu_s / max(len(agent.seqs), 1) * 1e3
            results[kind] = {
                "expected_frames": expected, "bare_frames": len(bare.seqs),
                "agent_frames": len(agent.seqs), "stored_frames": agent.extra["stored_frames"],
                "agent_drops_source": agent.extra["source_dropped"],
                "agent_drops_seq_gaps": agent.seq_gaps, "bare_seq_gaps": bare.seq_gaps,
                "source_only_frames": len(alone.seqs),
                "source_only_drops": alone.extra["source_dropped"] + alone.seq_gaps,
                "source_only_latency_ms_p50": percentile_ms(alone.latency_ns, 50),
                "source_only_cpu_ms_per_frame": alone.cpu_s / max(len(alone.seqs), 1) * 1e3,
                "bare_latency_ms_p50": b50, "bare_latency_ms_p99": percentile_ms(bare.latency_ns, 99),
                "agent_latency_ms_p50": a50,
                "agent_latency_ms_p99": percentile_ms(agent.latency_ns, 99),
                "overhead_ms_per_frame": a50 - b50,
                "bare_cpu_ms_per_frame": b_cpu, "agent_cpu_ms_per_frame": a_cpu,
                "cpu_ratio": a_cpu / b_cpu if b_cpu > 0 else float("inf"),
                "points_per_frame": agent.extra["points_per_frame"],
            }
    print(f"{args.seconds:g} s at {args.fps:g} fps, {args.width}x{args.height}; pipeline: the "
          "recorder with source -> color-markers -> marker-depth -> store + trial video")
    for kind, r in results.items():
        print(f"\n[{kind}]  frames expected {r['expected_frames']}, bare {r['bare_frames']}, "
              f"agent {r['agent_frames']} (stored {r['stored_frames']})")
        print(f"  drops added by the agent: {r['agent_drops_source']} (source count), "
              f"{r['agent_drops_seq_gaps']} (seq gaps); bare loop seq gaps {r['bare_seq_gaps']}")
        print(f"  capture->in hand (bare)                p50 {r['bare_latency_ms_p50']:.3f} ms  "
              f"p99 {r['bare_latency_ms_p99']:.3f} ms")
        print(f"  capture->in hand (source plugin only)  p50 "
              f"{r['source_only_latency_ms_p50']:.3f} ms  CPU "
              f"{r['source_only_cpu_ms_per_frame']:.3f} ms/frame, {r['source_only_frames']} "
              f"frames, {r['source_only_drops']} drops")
        print(f"  capture->3D points, about to be stored (agent)  p50 {r['agent_latency_ms_p50']:.3f} ms  "
              f"p99 {r['agent_latency_ms_p99']:.3f} ms")
        print(f"  per-frame overhead capture->3D points: {r['overhead_ms_per_frame']:.3f} ms "
              f"(p50 difference)")
        print(f"  CPU per frame: bare {r['bare_cpu_ms_per_frame']:.3f} ms, agent "
              f"{r['agent_cpu_ms_per_frame']:.3f} ms, ratio {r['cpu_ratio']:.1f}x; "
              f"{r['points_per_frame']:.2f} 3D points per frame")
    if args.json:
        print(json.dumps(results))
    lost = {k: r for k, r in results.items()
            if r["agent_drops_source"] or r["agent_drops_seq_gaps"] or r["source_only_drops"]
            or r["agent_frames"] < 0.98 * r["expected_frames"]}
    if lost:
        print(f"\nFAIL: the agent dropped frames on {', '.join(lost)}", file=sys.stderr)
        return 1
    print("\nOK: zero drops added by the agent")
    return 0


if __name__ == "__main__":
    sys.exit(main())
