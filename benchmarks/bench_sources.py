"""Camera sources under load: does the agent drop frames, and what does a frame cost it?

For each source (`v4l2`, `depthai`) its emulated camera streams the synthetic marker-glove
scene at 60 fps in real time (`hil_mocks.fake_oak`, frames pre-rendered by
`hil_mocks.synthetic_scene` so the camera itself costs almost nothing). Three runs per source,
in this one process:

* bare loop (baseline): the emulated camera's own output consumed directly — the V4L2 fake
  backend's `read()`, or the OAK fake's `MessageQueue.get()` + `getCvFrame()` — no agent code;
* source only: the source plugin's `read()` with nothing behind it (its own bookkeeping);
* agent: the source plugin → `color-markers` → `marker-depth` → the store's `Writer`
  (frames, keypoints and points3d rows, as the recorder writes them) plus the trial video,
  threaded as the recorder is: a capture thread only moves frames from `source.read()` into
  an inbox, and the processing loop consumes the inbox.

Printed per source: frames expected/got, drops seen by the agent (the source's own count and
the seq gaps a recorder would count; the camera drops nothing, so every drop is the agent's),
capture→stored latency (p50/p99) against the bare loop's capture→in-hand latency, the
per-frame overhead (difference of medians), and CPU time per frame for both, as ratios.

    python benchmarks/bench_sources.py            # 60 s per run (6 runs)
    python benchmarks/bench_sources.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import tempfile
import threading
import time
from datetime import timedelta
from pathlib import Path

import numpy as np

from edge_agent.plugins import default_host
from edge_agent.store import Writer
from edge_agent.store import store as st
from edge_agent.types import PluginContext, canonical_name
from edge_agent.video import VideoSink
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


def agent_loop(kind: str, device: ScenarioDevice, opts: dict, workdir: Path, seconds: float,
               video: bool) -> Run:
    host = default_host()
    calibration = workdir / "camera.json"
    ctx = PluginContext(config_dir=workdir, data_dir=workdir)
    detector = host.get("detector", "color-markers").create({}, ctx)
    estimator = host.get("estimator", "marker-depth").create({"calibration": str(calibration)}, ctx)
    source = make_source(kind, device, opts, ctx)
    writer = Writer(workdir / f"{kind}.db")
    session = writer.run(lambda db: st.create_session(db, subject="bench", config={},
                                                      plugins=[], workdir=workdir))
    trial = writer.run(lambda db: st.start_trial(
        db, session_id=session.id, index=0, go_t_ns=time.monotonic_ns(),
        start_t_ns=time.monotonic_ns(), kinematics={}, video_path="", timestamps_path=""))
    sink = VideoSink(workdir / f"{kind}.avi", workdir / f"{kind}.timestamps.csv",
                     opts["fps"]) if video else None
    run = Run()
    n_points = 0
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    stop = threading.Event()

    def capture() -> None:
        while not stop.is_set():
            frame = source.read(0.5)
            if frame is not None:
                inbox.put(frame)
        inbox.put(None)

    source.open()
    cpu0 = time.process_time()
    reader = threading.Thread(target=capture, name="capture", daemon=True)
    reader.start()
    threading.Timer(seconds, stop.set).start()
    index = 0
    backlog = 0
    while (frame := inbox.get()) is not None:
        backlog = max(backlog, inbox.qsize())
        dropped = frame.seq - run.seqs[-1] - 1 if run.seqs else 0
        run.seqs.append(frame.seq)
        writer.insert("frames", {"trial_id": trial.id, "frame_index": index, "seq": frame.seq,
                                 "t_ns": frame.t_ns, "device_t_ns": frame.device_t_ns,
                                 "dropped_before": max(dropped, 0)})
        if sink is not None:
            sink.write(frame.image, index, frame.t_ns)
        kps = detector.detect(frame)
        writer.insert_many("keypoints", [
            {"trial_id": trial.id, "frame_index": index, "name": canonical_name(k.name),
             "u_px": k.u_px, "v_px": k.v_px, "confidence": k.confidence,
             "radius_px": k.radius_px} for k in kps.points.values()])
        pts = estimator.estimate(kps, frame)
        writer.insert_many("points3d", [
            {"trial_id": trial.id, "frame_index": index, "name": canonical_name(p.name),
             "x_mm": p.x_mm, "y_mm": p.y_mm, "z_mm": p.z_mm, "quality": p.quality}
            for p in pts.points.values()])
        n_points += len(pts.points)
        captured_ns = frame.device_t_ns if kind == "v4l2" else frame.t_ns
        run.latency_ns.append(time.monotonic_ns() - captured_ns)
        index += 1
    run.cpu_s = time.process_time() - cpu0
    reader.join()
    health = source.health()
    source.close()
    if sink is not None:
        sink.close()
    writer.flush()
    stored = writer.run(lambda db: db.execute(
        "select count(*) from frames where trial_id = ?", [trial.id]).fetchone()[0])
    writer.close()
    run.extra = {"source_dropped": health.n_dropped, "stored_frames": stored,
                 "points_per_frame": n_points / max(index, 1), "fps": health.fps,
                 "max_backlog": backlog}
    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each run")
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--sources", default="v4l2,depthai")
    ap.add_argument("--no-video", action="store_true", help="leave the trial video out")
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
                               workdir, args.seconds, video=not args.no_video)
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
                "max_inbox_backlog": agent.extra["max_backlog"],
            }
    print(f"{args.seconds:g} s at {args.fps:g} fps, {args.width}x{args.height}, "
          f"video {'off' if args.no_video else 'on'}; pipeline: source -> color-markers -> "
          "marker-depth -> store")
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
        print(f"  capture->queued to the store (agent)  p50 {r['agent_latency_ms_p50']:.3f} ms  "
              f"p99 {r['agent_latency_ms_p99']:.3f} ms")
        print(f"  per-frame overhead capture->store: {r['overhead_ms_per_frame']:.3f} ms "
              f"(p50 difference)")
        print(f"  CPU per frame: bare {r['bare_cpu_ms_per_frame']:.3f} ms, agent "
              f"{r['agent_cpu_ms_per_frame']:.3f} ms, ratio {r['cpu_ratio']:.1f}x; "
              f"{r['points_per_frame']:.2f} 3D points per frame; largest inbox backlog "
              f"{r['max_inbox_backlog']} frames")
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
