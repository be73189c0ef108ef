"""onnx-hands inside the real recorder at 60 fps, by intra-op thread count.

`bench_detectors.py` times a detector alone, back to back. In a recording the detector shares
the two cores with the capture thread (here: rendering the next frame, as a camera's decode
would), the trial video's JPEG encoder and the store's writer, and it waits up to a frame
period between calls, so a thread pool's workers have gone to sleep by the next frame. This
runs the `Recorder` on a paced 60 fps hand clip with onnx-hands lite in tracking mode and
hand-pnp, once per thread count per round (rounds interleaved), and times every `detect` call
through a wrapping detector plugin. Baseline: the same detector on the same frames, called
back to back outside the recorder in the same round. Printed per thread count: the detector's
latency (median, mean, p90, p99), the process CPU time per frame (every thread of the agent),
frames stored and sequence gaps, and the ratio of the median in the recorder to the baseline's.

    python benchmarks/bench_hands_recorder.py
    python benchmarks/bench_hands_recorder.py --threads 1,2 --seconds 20 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_detectors import Clip
from edge_agent import config as config_mod
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import default_host
from edge_agent.recorder import Recorder
from edge_agent.types import Frame, PluginContext, SourceEnded
from hil_mocks.synthetic_scene import Scenario

FPS = 60.0
WIDTH, HEIGHT = 640, 480
WARM_UP_FRAMES = 30  # the first calls allocate and find the hand


class PacedClip:
    """The hand clip as a 60 fps camera: frame k is rendered at its due time, stamped when read."""

    clip: Clip | None = None
    n_frames = 0
    start_ns = 0

    def __init__(self, options, ctx) -> None:
        self.k = 0
        self.fps = FPS

    def open(self) -> None:
        pass

    def read(self, timeout_s):
        if self.k >= self.n_frames:
            raise SourceEnded()
        wait_s = (self.start_ns + int(self.k * 1e9 / FPS) - time.monotonic_ns()) / 1e9
        if wait_s > 0:
            time.sleep(wait_s)
        frame = Frame(self.clip.frame(self.k % len(self.clip)), time.monotonic_ns(), self.k)
        self.k += 1
        return frame

    def close(self) -> None:
        pass


class TimedDetector:
    """onnx-hands as the host creates it, with the wall time of every call kept."""

    inner_factory = None
    latencies_ms: list[float] = []
    cpu_at_first_frame_s: float | None = None  # so the CPU per frame leaves out loading models

    def __init__(self, options, ctx) -> None:
        self.inner = self.inner_factory(options, ctx)

    def detect(self, frame):
        if TimedDetector.cpu_at_first_frame_s is None:
            TimedDetector.cpu_at_first_frame_s = time.process_time()
        t0 = time.perf_counter_ns()
        out = self.inner.detect(frame)
        self.latencies_ms.append((time.perf_counter_ns() - t0) / 1e6)
        return out

    def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if close:
            close()


class _BenchPlugin:
    def __init__(self, onnx_hands) -> None:
        self.onnx_hands = onnx_hands

    @hookimpl
    def register_sources(self, register):
        register("paced-hand-clip", PacedClip, options={})

    @hookimpl
    def register_detectors(self, register):
        register("timed-onnx-hands", TimedDetector, options=self.onnx_hands.options,
                 provides=self.onnx_hands.provides)


def detector_options(threads: int) -> dict:
    return {"model": "lite", "tracking": True, "max_hands": 1, "intra_op_threads": threads}


def in_recorder(host, workdir: Path, calibration: Path, threads: int, n_frames: int,
                label: str) -> dict:
    PacedClip.n_frames = n_frames
    PacedClip.start_ns = time.monotonic_ns() + int(1.5e9)  # the camera starts once the agent is up
    TimedDetector.latencies_ms = []
    TimedDetector.cpu_at_first_frame_s = None
    cfg = config_mod.parse({
        "store": {"path": str(workdir / f"{label}.db")},
        "source": {"plugin": "paced-hand-clip"},
        "detector": {"plugin": "timed-onnx-hands", **detector_options(threads)},
        "estimator": {"plugin": "hand-pnp", "calibration": str(calibration)},
        "session": {"subject": "BENCH", "trials": 1, "trial_duration_s": 3600.0,
                    "pre_roll_s": 0.0},
    }, host, base_dir=workdir)
    recorder = Recorder(cfg, host, go_schedule_ns=[PacedClip.start_ns])
    result = recorder.run()[0]
    cpu_s = time.process_time() - TimedDetector.cpu_at_first_frame_s
    return {"ms": TimedDetector.latencies_ms[WARM_UP_FRAMES:], "stored": result.n_frames,
            "gaps": result.n_dropped, "cpu_ms": cpu_s * 1e3 / max(1, result.n_frames)}


def back_to_back(provider, ctx, clip: Clip, threads: int, n_frames: int) -> list[float]:
    detector = provider.create(detector_options(threads), ctx)
    ms = []
    for k in range(n_frames):
        image = clip.frame(k % len(clip))
        t0 = time.perf_counter_ns()
        detector.detect(Frame(image, t0, k))
        ms.append((time.perf_counter_ns() - t0) / 1e6)
    return ms[WARM_UP_FRAMES:]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", default="1,2", help="intra-op thread counts to compare")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each recording")
    parser.add_argument("--rounds", type=int, default=3, help="recordings per thread count")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args()
    threads = [int(t) for t in args.threads.split(",")]

    host = default_host()
    onnx_hands = host.get("detector", "onnx-hands")
    if not onnx_hands.available:
        sys.exit(f"bench_hands_recorder: onnx-hands is unavailable: {onnx_hands.unavailable}")
    TimedDetector.inner_factory = onnx_hands.factory
    host.add(_BenchPlugin(onnx_hands), name="bench-hands-recorder", origin="benchmark")
    PacedClip.clip = clip = Clip(120)
    n_frames = int(args.seconds * FPS)
    runs = {n: {"ms": [], "bare_ms": [], "stored": 0, "gaps": 0, "cpu_ms": []} for n in threads}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        calibration = workdir / "camera.json"
        calibration.write_text(json.dumps(Scenario(n_trials=1).camera_calibration(WIDTH, HEIGHT)))
        ctx = PluginContext(config_dir=workdir, data_dir=workdir)
        for r in range(args.rounds):
            for n in threads:
                run = runs[n]
                run["bare_ms"] += back_to_back(onnx_hands, ctx, clip, n, min(n_frames, 300))
                got = in_recorder(host, workdir, calibration, n, n_frames, f"t{n}-r{r}")
                run["ms"] += got["ms"]
                run["stored"] += got["stored"]
                run["gaps"] += got["gaps"]
                run["cpu_ms"].append(got["cpu_ms"])
    rows = []
    for n, run in runs.items():
        ms, bare = np.array(run["ms"]), np.array(run["bare_ms"])
        rows.append({"intra_op_threads": n, "median_ms": float(np.median(ms)),
                     "mean_ms": float(ms.mean()), "p90_ms": float(np.percentile(ms, 90)),
                     "p99_ms": float(np.percentile(ms, 99)),
                     "cpu_ms_per_frame": float(np.mean(run["cpu_ms"])),
                     "stored": run["stored"], "expected": n_frames * args.rounds,
                     "gaps": run["gaps"], "bare_median_ms": float(np.median(bare)),
                     "ratio": float(np.median(ms) / np.median(bare))})
    if args.json:
        print(json.dumps({"fps": FPS, "seconds": args.seconds, "rounds": args.rounds,
                          "rows": rows}, indent=2))
        return
    print(f"onnx-hands lite tracking + hand-pnp in the recorder, {WIDTH}x{HEIGHT} at "
          f"{FPS:g} fps, {args.rounds} × {args.seconds:g} s per thread count, interleaved")
    print(f"{'threads':>7} {'median':>8} {'mean':>8} {'p90':>8} {'p99':>8} {'cpu/frame':>10} "
          f"{'stored':>11} {'gaps':>5} {'bare':>8} {'ratio':>6}")
    for r in rows:
        print(f"{r['intra_op_threads']:>7} {r['median_ms']:6.2f}ms {r['mean_ms']:6.2f}ms "
              f"{r['p90_ms']:6.2f}ms {r['p99_ms']:6.2f}ms {r['cpu_ms_per_frame']:8.2f}ms "
              f"{r['stored']:>5}/{r['expected']:<5} {r['gaps']:>5} {r['bare_median_ms']:6.2f}ms "
              f"{r['ratio']:6.2f}")
    print("latency: each detect call in the recorder; cpu/frame: the whole agent's process CPU "
          "time per stored frame; bare: the same detector called back to back outside the "
          "recorder in the same rounds; ratio: median in the recorder over bare")


if __name__ == "__main__":
    main()
