"""Detector latency at 640×480: onnx-hands (lite/full × every-frame/tracking), MediaPipe, markers.

The hand detectors see the same frames in the same run: a real hand photo (640×480, from
Debian's opencv-doc, see tests/data/hands/README.md) sliding and turning slowly across the
frame, so tracking has something to follow. `color-markers` sees what it is for, the
synthetic marker scene of `hil_mocks` through a reach at the same size (on the hand photo it
would time the path that finds nothing). Rounds are interleaved (each detector runs the whole clip
once per round, in turn) so that load from other processes spreads over all of them.

Each frame is rendered just before it is timed, as a source hands over a frame it has just
decoded or converted (and the recorder has just encoded it to the trial video): a clip of
pre-rendered frames (55 MB at 60 frames) would make every detector read its frame from main
memory instead, which a live pipeline does only for the few buffered pre-roll frames at a
trial's start. `--cold-frames` times that case instead.

Each row is compared with MediaPipe's own time on the same frames: `onnx-hands` against
`mediapipe-hands` with the same model and mode, `color-markers` against MediaPipe lite in
tracking mode. Without mediapipe installed, the ratios are to `onnx-hands` lite with palm
detection on every frame, and the output says so. A last row runs the lite landmark model
bare (no crop, no geometry), so the share of a detector's time that is the model itself, on
the host as fast as it is during this run, shows beside it.

    python benchmarks/bench_detectors.py
    python benchmarks/bench_detectors.py --rounds 10 --threads 1,2 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from edge_agent.plugins import PluginUnavailable, default_host
from edge_agent.types import Frame, Keypoints2D, PluginContext
from edge_agent_plugins.onnx_hands import default_intra_op_threads

PHOTO = Path(__file__).resolve().parent.parent / "tests" / "data" / "hands" / "hand_side_src.jpg"
WIDTH, HEIGHT = 640, 480


class Clip:
    """`n` frames of the hand photo moving a few px and turning a little per frame."""

    def __init__(self, n: int, *, prerender: bool = False) -> None:
        image = cv2.imread(str(PHOTO))
        if image is None:
            sys.exit(f"bench_detectors: missing {PHOTO}")
        self.photo = cv2.resize(image, (WIDTH, HEIGHT))
        self.n = n
        self._frames = [self.render(i) for i in range(n)] if prerender else None

    def __len__(self) -> int:
        return self.n

    def render(self, i: int) -> np.ndarray:
        angle = 8.0 * math.sin(2 * math.pi * i / self.n)
        m = cv2.getRotationMatrix2D((WIDTH / 2, HEIGHT / 2), angle, 1.0)
        m[:, 2] += (40.0 * math.sin(2 * math.pi * i / self.n),
                    20.0 * math.cos(2 * math.pi * i / self.n))
        return cv2.warpAffine(self.photo, m, (WIDTH, HEIGHT), borderMode=cv2.BORDER_REPLICATE)

    def frame(self, i: int) -> np.ndarray:
        """Frame `i`: freshly rendered, or read back from the pre-rendered clip."""
        return self._frames[i] if self._frames is not None else self.render(i)


class MarkerClip(Clip):
    """`n` frames of the synthetic marker scene over one reach, for `color-markers`."""

    def __init__(self, n: int, *, prerender: bool = False) -> None:
        from hil_mocks.synthetic_scene import Scenario

        self.scene = Scenario(n_trials=1)
        trial = self.scene.trials[0]
        self.times_s = np.linspace(trial.go_s - 0.5, trial.end_s, n)
        self.n = n
        self._frames = [self.render(i) for i in range(n)] if prerender else None

    def render(self, i: int) -> np.ndarray:
        return self.scene.render(float(self.times_s[i]), WIDTH, HEIGHT)


def thread_suffix(n: int, threads: list[int]) -> str:
    return f" {n}t" if len(threads) > 1 else ""


def configs(threads: list[int]) -> list[tuple[str, str, dict]]:
    """(label, plugin, options) of every run."""
    out = []
    for model in ("lite", "full"):
        for tracking in (False, True):
            mode = "tracking" if tracking else "every-frame"
            for n in threads:
                suffix = thread_suffix(n, threads)
                out.append((f"onnx-hands {model} {mode}{suffix}", "onnx-hands",
                            {"model": model, "tracking": tracking, "max_hands": 1,
                             "intra_op_threads": n}))
            out.append((f"mediapipe-hands {model} {mode}", "mediapipe-hands",
                        {"model": model, "tracking": tracking, "max_hands": 1}))
    out.append(("color-markers", "color-markers", {}))
    return out


MODEL_ALONE = "lite landmark model alone"


class LandmarkModelAlone:
    """The lite landmark model run bare, as onnx-hands runs it: what the host gives the model.

    On a shared virtual machine the host's speed drifts by tens of percent from one minute
    to the next; this row, interleaved with the others, shows how much of a detector's time
    is the model itself in this very run. It runs with the thread count and session options
    the targets are judged at, so it is their model as they run it.
    """

    def __init__(self, threads: int) -> None:
        import onnxruntime as ort

        from edge_agent import models
        from edge_agent_plugins.onnx_hands import session_options

        self.session = ort.InferenceSession(str(models.model_path("hand_landmark_lite.onnx")),
                                            session_options(threads),
                                            providers=["CPUExecutionProvider"])
        self.tensor = np.random.default_rng(0).integers(0, 256, (1, 224, 224, 3),
                                                        dtype=np.uint8)

    def detect(self, frame: Frame) -> Keypoints2D:
        self.session.run(None, {"input": self.tensor})
        return Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)


def baseline_of(plugin: str, options: dict, have_mediapipe: bool, fallback: str) -> str:
    if not have_mediapipe:
        return fallback
    if plugin == "color-markers":
        return "mediapipe-hands lite tracking"
    mode = "tracking" if options["tracking"] else "every-frame"
    return f"mediapipe-hands {options['model']} {mode}"


TRACKING_TARGET_MS = 5.0


def judge_targets(rows: list[dict], tracking: str, have_mediapipe: bool) -> list[dict]:
    """The issue's two latency targets, judged on this run's medians."""
    by_label = {r["detector"]: r for r in rows}
    out = []
    if tracking in by_label:
        ms = by_label[tracking]["median_ms"]
        out.append({"target": f"{tracking} <= {TRACKING_TARGET_MS:g} ms",
                    "met": ms <= TRACKING_TARGET_MS, "measured": f"{ms:.2f} ms"})
    if have_mediapipe:
        ratios = [r["ratio"] for r in rows if r["detector"].startswith("onnx-hands")]
        out.append({"target": "onnx-hands never slower than mediapipe in the same mode",
                    "met": max(ratios) <= 1.0,
                    "measured": f"ratios {min(ratios):.2f}-{max(ratios):.2f}"})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60, help="frames in the clip")
    parser.add_argument("--rounds", type=int, default=5, help="passes over the clip per detector")
    parser.add_argument("--threads", default=str(default_intra_op_threads()),
                        help="onnx-hands intra-op thread counts to compare, e.g. 1,2 "
                             "(default: onnx-hands' own default here)")
    parser.add_argument("--cold-frames", action="store_true",
                        help="pre-render the clip, so each frame is read from main memory")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    # the targets are judged at the detector's default thread count when it is among them
    judged = default_intra_op_threads() if default_intra_op_threads() in threads else threads[0]

    host = default_host()
    ctx = PluginContext(config_dir=Path.cwd(), data_dir=Path.cwd())
    frames = Clip(args.frames, prerender=args.cold_frames)
    marker_frames = MarkerClip(args.frames, prerender=args.cold_frames)
    runs, notes = {}, []
    for label, plugin, options in configs(threads):
        try:
            provider = host.get("detector", plugin)
            runs[label] = {"plugin": plugin, "options": options,
                           "detector": provider.create(options, ctx), "ms": [], "found": 0,
                           "cpu_s": 0.0}
        except (KeyError, PluginUnavailable) as exc:
            note = f"{plugin}: {exc}"
            if note not in notes:
                notes.append(note)
    have_mediapipe = any(r["plugin"] == "mediapipe-hands" for r in runs.values())
    if not any(r["plugin"] == "onnx-hands" for r in runs.values()):
        sys.exit("bench_detectors: onnx-hands is unavailable; " + "; ".join(notes))
    # no hand and no baseline: its ratio would compare it with a detector finding one
    runs[MODEL_ALONE] = {"plugin": "model", "options": {}, "ms": [], "found": 0, "cpu_s": 0.0,
                         "detector": LandmarkModelAlone(judged)}

    for run in runs.values():  # warm-up: first inference allocates, first frame detects
        run["clip"] = marker_frames if run["plugin"] == "color-markers" else frames
        for i in range(5):
            run["detector"].detect(Frame(image=run["clip"].frame(i), t_ns=0, seq=0))
        run["palm_runs0"] = getattr(run["detector"], "palm_runs", 0)
    for _ in range(args.rounds):
        for run in runs.values():
            det = run["detector"]
            for i in range(len(frames)):
                image = run["clip"].frame(i)
                cpu0, t0 = time.process_time_ns(), time.perf_counter_ns()
                kp = det.detect(Frame(image=image, t_ns=t0, seq=i))
                run["ms"].append((time.perf_counter_ns() - t0) / 1e6)
                run["cpu_s"] += (time.process_time_ns() - cpu0) / 1e9
                run["found"] += bool(kp.points)

    fallback = "onnx-hands lite every-frame" + thread_suffix(judged, threads)
    rows = []
    for label, run in runs.items():
        ms = np.array(run["ms"])
        base = (None if run["plugin"] == "model" else
                baseline_of(run["plugin"], run["options"], have_mediapipe, fallback))
        base_ms = float(np.median(runs[base]["ms"])) if base in runs else float("nan")
        rows.append({"detector": label, "median_ms": float(np.median(ms)),
                     "mean_ms": float(ms.mean()), "p10_ms": float(np.percentile(ms, 10)),
                     "cpu_ms": run["cpu_s"] * 1e3 / len(ms),
                     "p90_ms": float(np.percentile(ms, 90)),
                     "frames_with_keypoints": run["found"] / len(ms), "baseline": base,
                     "ratio": float(np.median(ms)) / base_ms if base else None,
                     "palm_runs_per_frame": (run["detector"].palm_runs - run["palm_runs0"])
                     / len(ms) if run["plugin"] == "onnx-hands" else None})
    medians = {r["detector"]: r["median_ms"] for r in rows}
    tracking = "onnx-hands lite tracking" + thread_suffix(judged, threads)
    share_note = (f"{tracking}: {medians[tracking]:.2f} ms, of which the landmark model alone "
                  f"takes {medians[MODEL_ALONE]:.2f} ms in this run; the rest is the crop, "
                  "the projection and the next ROI" if tracking in medians else "")
    targets = judge_targets(rows, tracking, have_mediapipe)
    for run in runs.values():
        close = getattr(run["detector"], "close", None)
        if close:
            close()

    baseline_note = ("ratios are to mediapipe-hands in the same model and mode (color-markers: "
                     "to mediapipe-hands lite tracking)" if have_mediapipe else
                     f"mediapipe-hands is not installed: ratios are to {fallback}, "
                     "not to MediaPipe")
    if args.json:
        print(json.dumps({"frame": [WIDTH, HEIGHT], "frames": len(frames), "rounds": args.rounds,
                          "cold_frames": args.cold_frames,
                          "mediapipe": have_mediapipe, "note": baseline_note,
                          "model_share": share_note, "targets": targets,
                          "unavailable": notes, "rows": rows}, indent=2))
        return
    print(f"per-frame detector latency at {WIDTH}x{HEIGHT}, {len(frames)} frames × "
          f"{args.rounds} rounds, interleaved, "
          f"{'frames pre-rendered (cold)' if args.cold_frames else 'each frame fresh'}")
    for note in notes:
        print(f"  unavailable: {note}")
    print(f"  {baseline_note}")
    print(f"{'detector':34} {'median':>8} {'mean':>8} {'p10':>8} {'p90':>8} {'cpu':>8} "
          f"{'found':>6} {'palm/f':>6} {'ratio':>6}")
    for r in rows:
        palm = "" if r["palm_runs_per_frame"] is None else f"{r['palm_runs_per_frame']:.2f}"
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        print(f"{r['detector']:34} {r['median_ms']:6.2f}ms {r['mean_ms']:6.2f}ms "
              f"{r['p10_ms']:6.2f}ms {r['p90_ms']:6.2f}ms {r['cpu_ms']:6.2f}ms "
              f"{r['frames_with_keypoints']:6.0%} "
              f"{palm:>6} {ratio:>6}")
    print("ratio: median over the baseline's median; p10: the least disturbed decile on a "
          "shared machine; cpu: process CPU time per frame, all threads; palm/f: palm "
          "detector runs per frame")
    if share_note:
        print(share_note)
    for target in targets:
        print(f"target {target['target']}: {'met' if target['met'] else 'NOT met'} "
              f"({target['measured']})")


if __name__ == "__main__":
    main()
