"""Accuracy and per-frame cost of the hand estimators on random synthetic hands.

    python benchmarks/hand_estimators.py [--hands 200] [--seed 5] [--rounds 7]

Each hand is the adult model of tests/hand_synth.py with random thumb/index flexion, a random
pose 350-750 mm from a 640×480 camera (f = 600 px), left and right hands alternating, and
0.5 px landmark noise. hand-pnp also gets the network's world landmarks, with 1 mm of noise,
since its accuracy rests on them. Prints error percentiles (mm) of the clinical points and the
time per frame of each estimator, with its ratio to hand-pnp.

Timing: the accuracy pass runs first and warms every estimator up (imports, OpenCV's first
calls, caches); then `--rounds` timed rounds follow. In each, every hand goes to every
estimator in turn (the order rotating from call to call) and each call is timed on its own,
so load from other processes falls on all estimators alike. Printed per estimator: ms/frame
as each hand's fastest call over the rounds, averaged over the hands (the figure least
disturbed by a loaded machine), the median round's mean, the ratio of the first figure to
hand-pnp's, and the range of the per-round ratios.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import hand_synth as hs  # noqa: E402
from edge_agent.plugins import PluginHost  # noqa: E402
from edge_agent.types import PluginContext  # noqa: E402

CLINICAL = ("wrist", "thumb_tip", "index_tip")


def scenes(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for i in range(n):
        flexion = {"thumb": tuple(rng.uniform(0, 35, 3)), "index_finger": tuple(rng.uniform(0, 50, 3))}
        model = hs.hand_model(flexion)
        if i % 2:
            model = {k: p * np.array([-1.0, 1.0, 1.0]) for k, p in model.items()}
        R, t = hs.pose(tuple(rng.normal(0, 0.6, 3)),
                       (rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(350, 750)))
        truth = hs.in_camera(model, R, t)
        centre = np.mean([model[k] for k in ("wrist", "index_finger_mcp", "pinky_mcp")], axis=0)
        world = {k: p - centre + rng.normal(0, 1.0, 3) for k, p in model.items()}
        kp = hs.keypoints(hs.project(truth), noise_px=0.5, seed=i, world_mm=world)
        yield kp, truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hands", type=int, default=200)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=7, help="timed rounds after the warm-up")
    args = ap.parse_args()
    host = PluginHost(strict=False)
    host.load_entrypoints()
    with tempfile.TemporaryDirectory() as tmp:
        hs.write_calibration(Path(tmp) / "camera.json")
        ctx = PluginContext(config_dir=Path(tmp), data_dir=Path(tmp))
        def make(name, **options):
            return host.get("estimator", name).create({"calibration": "camera.json", **options}, ctx)

        hand_pnp, finger_pnp = make("hand-pnp"), make("finger-pnp")
        known = {"right": make("finger-pnp", hand="right"), "left": make("finger-pnp", hand="left")}
        estimators = {"hand-pnp": lambda i: hand_pnp, "finger-pnp": lambda i: finger_pnp,
                      "finger-pnp/hand": lambda i: known["left" if i % 2 else "right"]}
        data = list(scenes(args.hands, args.seed))
        frame = hs.frame()
        errors = {}
        for name, pick in estimators.items():  # the accuracy pass, also the warm-up
            errs = {p: [] for p in CLINICAL}
            outs = [pick(i).estimate(kp, frame) for i, (kp, _) in enumerate(data)]
            for out, (_, truth) in zip(outs, data):
                for p in CLINICAL:
                    q = out.points.get(p)
                    true = truth["index_finger_tip" if p == "index_tip" else p]
                    errs[p].append(np.nan if q is None else np.linalg.norm(q.as_array() - true))
            errors[name] = errs
        names = list(estimators)
        times = {name: np.zeros((args.rounds, len(data))) for name in names}  # s per call
        clock = time.perf_counter
        for r in range(args.rounds):
            for i, (kp, _) in enumerate(data):
                k = (r * len(data) + i) % len(names)
                for name in names[k:] + names[:k]:  # each hand by every estimator, in turn
                    estimator = estimators[name](i)
                    t0 = clock()
                    estimator.estimate(kp, frame)
                    times[name][r, i] = clock() - t0
    print(f"{args.hands} synthetic hands, 0.5 px landmark noise (hand-pnp: + 1 mm world-landmark "
          "noise; finger-pnp/hand: told which hand it is)")
    print(f"{'estimator':<16} {'point':<10} {'median':>7} {'p90':>7} {'p95':>7} {'max':>7} {'missing':>8}")
    for name, errs in errors.items():
        for p, e in errs.items():
            e = np.array(e)
            print(f"{name:<16} {p:<10} {np.nanmedian(e):7.1f} {np.nanpercentile(e, 90):7.1f} "
                  f"{np.nanpercentile(e, 95):7.1f} {np.nanmax(e):7.1f} {int(np.isnan(e).sum()):8d}")

    def best(t):  # each hand's least-disturbed call, averaged over the hands
        return t.min(axis=0).mean()

    base = times["hand-pnp"]
    print(f"time per frame, {args.rounds} rounds after a warm-up, the estimators interleaved "
          "hand by hand:")
    for name, t in times.items():
        per_round = t.sum(axis=1) / base.sum(axis=1)
        print(f"{name:<16} {best(t) * 1e3:6.3f} ms/frame (median round "
              f"{np.median(t.mean(axis=1)) * 1e3:6.3f})  ratio to hand-pnp "
              f"{best(t) / best(base):5.2f} (rounds {per_round.min():5.2f}-{per_round.max():5.2f})")


if __name__ == "__main__":
    main()
