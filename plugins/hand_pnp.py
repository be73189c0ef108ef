"""`hand-pnp`: the whole hand placed in the camera frame by PnP on the detector's own 3D hand.

A MediaPipe-style detector gives, besides 21 image landmarks, the same 21 points in metric
hand coordinates (`Keypoints2D.world_mm`). Those world landmarks are a rigid body for this
frame, so a PnP of them against their image positions gives the hand's pose in the camera,
and with it every landmark in camera millimetres. Twenty-one spread-out points constrain the
pose far better than one finger's few (the thesis's model), and the metric scale comes from
the network's hand model, not from a fixed segment length.

Rules:
- only landmarks with confidence >= `min_confidence` take part and only those are output;
  a landmark the detector did not see (outside the image, occluded) is left out, not placed
  from the model;
- after the fit, landmarks whose reprojection error exceeds `outlier_px` are dropped and the
  pose is refitted once, so one bad landmark cannot drag the hand;
- a frame with fewer than `min_points` usable landmarks, or whose RMS reprojection error
  stays above `max_rms_px`, gives no points;
- quality = landmark confidence × 1 / (1 + (rms / tolerance_px)²).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import (HAND_LANDMARKS, Frame, Keypoints2D, PluginContext, PluginError,
                              Point3D, Points3D, canonical_name)

from . import pnp_common

NAME = "hand-pnp"

OPTIONS = {
    **pnp_common.COMMON_OPTIONS,
    "min_points": Option(int, 8, "fewest usable landmarks to attempt a pose"),
    "outlier_px": Option(float, 12.0, "landmarks reprojecting further than this are dropped"),
}


@hookimpl
def register_estimators(register):
    register(NAME, HandPnP, options=OPTIONS,
             summary="PnP of the 21 image landmarks against the detector's metric world "
                     "landmarks: the whole hand in camera mm",
             requires={"landmarks21", "world_landmarks"})


class HandPnP:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        pnp_common.check_common(options, NAME)
        pnp_common.check_positive(options, ("outlier_px",), NAME)
        if options["min_points"] < 6:
            raise PluginError(f"{NAME}: min_points must be at least 6 (a rigid pose from fewer "
                              "landmarks is not reliable)")
        self.options = options
        self.camera = pnp_common.load_calibration(options["calibration"], ctx, NAME)

    def estimate(self, keypoints: Keypoints2D, frame: Frame) -> Points3D:
        out = Points3D(t_ns=keypoints.t_ns, seq=keypoints.seq)
        world = keypoints.world_mm
        if not world:
            return out
        camera = pnp_common.camera_for(frame, self.camera, NAME)
        seen = pnp_common.confident(keypoints, HAND_LANDMARKS, self.options["min_confidence"])
        names = [n for n in HAND_LANDMARKS if n in seen and _finite(world.get(n))]
        fit = self._fit(names, seen, world, camera)
        if fit is None:
            return out
        names, R, t, rms_px = fit
        quality = pnp_common.fit_quality(rms_px, self.options["tolerance_px"])
        for name in names:
            x, y, z = R @ np.asarray(world[name], dtype=float) + t
            kp = keypoints.get(name)
            label = canonical_name(name)
            out.points[label] = Point3D(label, float(x), float(y), float(z),
                                        quality=float(kp.confidence * quality))
        return out

    def _fit(self, names, seen, world, camera):
        """Pose from the usable landmarks, refitted once without the outliers."""
        pose = self._solve(names, seen, world, camera)
        if pose is None:
            return None
        keep = pose[2] <= self.options["outlier_px"]
        if not keep.all():
            names = [n for n, k in zip(names, keep) if k]
            pose = self._solve(names, seen, world, camera)
            if pose is None:
                return None
        R, t, residuals = pose
        rms_px = float(np.sqrt(np.mean(residuals ** 2)))
        if rms_px > self.options["max_rms_px"]:
            return None
        return names, R, t, rms_px

    def _solve(self, names, seen, world, camera):
        if len(names) < self.options["min_points"]:
            return None
        obj = np.array([world[n] for n in names], dtype=float)
        img = np.array([seen[n] for n in names], dtype=float)
        return pnp_common.solve_pose(obj, img, camera)


def _finite(point: Any) -> bool:
    return point is not None and len(point) == 3 and bool(np.all(np.isfinite(point)))
