"""Marker path on one core: synthetic scene rendering, color-markers, marker-depth.

Frames of a whole trial (rest, reach, grasp, lift, return) are rendered, then each stage runs
over the same frames. Baseline, measured in the same run on the same frames: one bare
`cv2.cvtColor(BGR→HSV)` per frame, the least a colour detector can do. Rounds are
interleaved and the best round of each stage is kept, so load from other processes on a
shared machine inflates no stage more than another. Printed: frames per second of each
stage and its ratio to the baseline. Targets at 640×480: rendering ≥ 300 fps, detection
≥ 400 fps.

    python benchmarks/bench_markers.py
    python benchmarks/bench_markers.py --size 1280x720 --rounds 7 --json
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

from edge_agent.plugins import default_host
from edge_agent.types import Frame, PluginContext
from hil_mocks.synthetic_scene import Scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x480", help="WxH (default 640x480)")
    ap.add_argument("--frames", type=int, default=240, help="frames per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: no pinning)")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    args = ap.parse_args()
    width, height = (int(x) for x in args.size.lower().split("x"))
    if args.core >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})
    cv2.setNumThreads(1)

    scene = Scenario(n_trials=1)
    tr = scene.trials[0]
    times = np.linspace(tr.go_s - 0.5, tr.end_s, args.frames)
    frames = [Frame(scene.render(t, width, height), int(t * 1e9), i) for i, t in enumerate(times)]
    host = default_host()
    with tempfile.TemporaryDirectory() as tmp:
        cal = Path(tmp) / "camera.json"
        cal.write_text(json.dumps(scene.camera_calibration(width, height)))
        ctx = PluginContext(config_dir=Path(tmp), data_dir=Path(tmp))
        detector = host.get("detector", "color-markers").create({}, ctx)
        estimator = host.get("estimator", "marker-depth").create({"calibration": str(cal)}, ctx)
        keypoints = [detector.detect(f) for f in frames]

        def render() -> None:
            for t in times:
                scene.render(t, width, height)

        def baseline() -> None:
            for f in frames:
                cv2.cvtColor(f.image, cv2.COLOR_BGR2HSV)

        def detect() -> None:
            for f in frames:
                detector.detect(f)

        def estimate() -> None:
            for f, kp in zip(frames, keypoints):
                estimator.estimate(kp, f)

        def both() -> None:
            for f in frames:
                estimator.estimate(detector.detect(f), f)

        stages = {"baseline cvtColor HSV": baseline, "render (synthetic scene)": render,
                  "detect (color-markers)": detect, "estimate (marker-depth)": estimate,
                  "detect + estimate": both}
        best = {name: float("inf") for name in stages}
        for _ in range(args.rounds):
            for name, fn in stages.items():
                t0 = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t0)
    fps = {name: len(frames) / s for name, s in best.items()}
    base = fps["baseline cvtColor HSV"]
    found = np.mean([len(kp.points) for kp in keypoints])
    if args.json:
        print(json.dumps({"size": [width, height], "frames": len(frames), "rounds": args.rounds,
                          "balls_per_frame": found,
                          "fps": fps, "ratio_to_baseline": {k: v / base for k, v in fps.items()}},
                         indent=2))
        return
    print(f"marker path at {width}x{height}, one core, {len(frames)} frames, best of "
          f"{args.rounds} rounds, {found:.2f} of 5 balls found per frame")
    for name, value in fps.items():
        print(f"  {name:26s} {value:8.0f} fps   {1000 / value:6.2f} ms   "
              f"{value / base:6.3f} × baseline")


if __name__ == "__main__":
    main()
