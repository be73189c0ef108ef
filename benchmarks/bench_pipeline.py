"""The recording pipeline on one core: synthetic → color-markers → marker-depth → store.

Two measurements, in this one process:

1. Throughput, pinned to one CPU core (`--cores` to change). The synthetic scene's frames (640×480, a whole trial's movement) are
   pre-rendered into memory and into an MJPG file. Baseline: a bare OpenCV loop that decodes
   that file and discards each frame. Pipeline: the real `Recorder` fed by a replay source as
   fast as it can take frames, one trial spanning them all: capture thread, color-markers,
   marker-depth, the store's writer (frames, keypoints, points3d) and the trial video. Printed:
   frames per second of each and their ratio. Target: the pipeline sustains ≥ 120 fps.
2. Real time, on every core: the synthetic source at 60 fps in real time through the same
   recorder for `--seconds`. The renderer is the camera here (about 8 ms a frame), so it
   gets the machine's other core as a real camera would cost the host nothing; printed:
   frames stored, drops (sequence gaps) added by the agent. Target: 0.

    python benchmarks/bench_pipeline.py               # 20 s real-time run
    python benchmarks/bench_pipeline.py --seconds 60
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from edge_agent import config as config_mod
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import default_host
from edge_agent.recorder import Recorder
from edge_agent.types import Frame, SourceEnded
from hil_mocks.synthetic_scene import Scenario

WIDTH, HEIGHT = 640, 480


class ReplaySource:
    """Hands out pre-rendered frames as fast as they are asked for, stamped when read."""

    frames: list[np.ndarray] = []

    def __init__(self, options, ctx):
        self.k = 0
        self.fps = 60.0

    def open(self):
        pass

    def read(self, timeout_s):
        if self.k >= len(self.frames):
            raise SourceEnded()
        frame = Frame(self.frames[self.k], time.monotonic_ns(), self.k)
        self.k += 1
        return frame

    def close(self):
        pass


class _ReplayPlugin:
    @hookimpl
    def register_sources(self, register):
        register("replay", ReplaySource, options={})


def render_trial(scenario: Scenario, n: int) -> list[np.ndarray]:
    t0 = scenario.trials[0].go_s - 0.2
    return [scenario.render(t0 + i / 60.0, WIDTH, HEIGHT) for i in range(n)]


def bare_decode_fps(frames: list[np.ndarray], workdir: Path) -> float:
    path = workdir / "baseline.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 60.0, (WIDTH, HEIGHT))
    for f in frames:
        writer.write(f)
    writer.release()
    cap = cv2.VideoCapture(str(path))
    n, t0 = 0, time.perf_counter()
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    elapsed = time.perf_counter() - t0
    cap.release()
    return n / elapsed


def _config(host, workdir: Path, source: dict, scenario: Scenario, duration_s: float):
    cal = workdir / "cam.json"
    cal.write_text(json.dumps(scenario.camera_calibration(WIDTH, HEIGHT)))
    return config_mod.parse({
        "store": {"path": str(workdir / f"bench-{source['plugin']}.db")},
        "source": source,
        "detector": {"plugin": "color-markers"},
        "estimator": {"plugin": "marker-depth", "calibration": str(cal)},
        "session": {"subject": "BENCH", "trials": 1, "trial_duration_s": duration_s,
                    "pre_roll_s": 0.0},
    }, host, base_dir=workdir)


def pipeline_fps(host, frames, scenario, workdir: Path) -> tuple[float, int]:
    ReplaySource.frames = frames
    cfg = _config(host, workdir, {"plugin": "replay"}, scenario, duration_s=3600.0)
    rec = Recorder(cfg, host, go_schedule_ns=[time.monotonic_ns()])
    t0 = time.perf_counter()
    results = rec.run()
    elapsed = time.perf_counter() - t0
    return results[0].n_frames / elapsed, results[0].n_frames


def realtime_drops(host, scenario_seconds: float, workdir: Path) -> dict:
    scenario = Scenario(n_trials=1, period_s=max(8.0, scenario_seconds + 1.0), first_go_s=0.5)
    start_ns = time.monotonic_ns() + int(2.0e9)  # the camera starts once the agent is up
    source = {"plugin": "synthetic", "fps": 60, "width": WIDTH, "height": HEIGHT, "trials": 1,
              "period_s": scenario.period_s, "first_go_s": 0.5, "start_ns": start_ns}
    cfg = _config(host, workdir, source, scenario, duration_s=scenario_seconds)
    rec = Recorder(cfg, host, go_schedule_ns=[start_ns + int(0.5e9)])
    r = rec.run()[0]
    health = rec.source.health()
    return {"stored": r.n_frames, "expected": int(scenario_seconds * 60) + 1,
            "seq_gaps": r.n_dropped, "source_dropped": health.n_dropped}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames in the throughput run")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of the real-time run")
    ap.add_argument("--cores", default="0", help="CPU cores to pin to (comma list)")
    args = ap.parse_args()
    cores = {int(c) for c in args.cores.split(",")}
    all_cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cores)
    cv2.setNumThreads(1)
    host = default_host()
    host.add(_ReplayPlugin(), name="bench-replay", origin="benchmark")
    scenario = Scenario(n_trials=1, first_go_s=0.5)
    frames = render_trial(scenario, args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        base = bare_decode_fps(frames, workdir)
        fps, n = pipeline_fps(host, frames, scenario, workdir)
        print(f"pinned to cores {sorted(cores)}, {WIDTH}x{HEIGHT}, {n} frames")
        print(f"baseline  OpenCV MJPG decode-and-discard : {base:8.1f} fps")
        print(f"pipeline  recorder+color-markers+marker-depth+store+video : {fps:8.1f} fps")
        print(f"ratio pipeline/baseline                  : {fps / base:8.2f}")
        print(f"target ≥ 120 fps                         : {'met' if fps >= 120 else 'NOT met'}")
        os.sched_setaffinity(0, all_cores)
        rt = realtime_drops(host, args.seconds, workdir)
        print(f"real time 60 fps for {args.seconds:.0f} s: stored {rt['stored']} of "
              f"{rt['expected']} frames, {rt['seq_gaps']} sequence gaps, "
              f"{rt['source_dropped']} dropped at the source (target 0)")


if __name__ == "__main__":
    main()
