"""The `stereo-depth` estimator: 3D keypoints from a depth frame aligned to the colour image.

An OAK's stereo depth (`Frame.depth_mm`, 0 = no depth) gives z along the optical axis for
every colour pixel, so any detector's 2D points become 3D by back-projection. A single pixel
is noisy and, at a fingertip, often falls off the finger onto the table, so depth is the median
of the valid pixels in a small window; when too few pixels are valid, or too few agree with
their median (the window straddles a depth edge), the point is left out rather than guessed.

Intrinsics come from the camera calibration JSON when one is configured (it has distortion
too), otherwise from the frame itself (`Frame.intrinsics`, the OAK's factory calibration).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import (Frame, Keypoints2D, PluginContext, PluginError, Point3D, Points3D,
                              canonical_name)

from . import pnp_common

NAME = "stereo-depth"
log = logging.getLogger(__name__)

#: Below this share of valid window pixels near the median, the window straddles a depth edge
#: (finger over table) and the median could be either surface, so the point is left out. A
#: MAD test would miss a 60/40 split, whose MAD is 0.
MIN_AGREEMENT = 2 / 3
#: Calibration and frames whose aspect ratios differ by more than this are not the same camera
#: mode (a crop, not a scale), so the calibration cannot simply be rescaled.
ASPECT_TOLERANCE = 0.01

OPTIONS = {
    "calibration": pnp_common.CALIBRATION_OPTION,
    "window_px": Option(int, 5, "side of the square depth window around each keypoint (odd)"),
    "min_valid_fraction": Option(float, 0.3, "leave a point out when fewer window pixels "
                                             "than this have depth"),
    "max_spread_mm": Option(float, 20.0, "window depths within this of the median agree; a "
                                         "point whose window mostly disagrees is left out"),
    "min_depth_mm": Option(float, 100.0, "depths nearer than this are invalid"),
    "max_depth_mm": Option(float, 5000.0, "depths farther than this are invalid"),
}


class Intrinsics:
    """K (and distortion) for one image size."""

    def __init__(self, K: np.ndarray, dist: np.ndarray | None, image_size: tuple[int, int]):
        self.K = np.asarray(K, dtype=float)
        self.dist = None if dist is None or not np.any(dist) else np.asarray(dist, dtype=float)
        self.image_size = image_size

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another output size (pixel centres stay centres)."""
        w0, h0 = self.image_size
        if (w0, h0) == (width, height):
            return self
        if abs(width / height - w0 / h0) > ASPECT_TOLERANCE * (w0 / h0):
            raise PluginError(f"stereo-depth: calibration is for {w0}x{h0} but frames are "
                              f"{width}x{height}, a different aspect ratio (a crop?); "
                              "calibrate at this size")
        sx, sy = width / w0, height / h0
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Intrinsics(K, self.dist, (width, height))

    def normalized(self, uv_px: np.ndarray) -> np.ndarray:
        """The rays through the N pixels (u, v) of `uv_px` (N x 2) as N rows (x/z, y/z),
        undistorted when distortion is known: one OpenCV call for all of them."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if self.dist is not None and len(uv):
            import cv2

            return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        y = (uv[:, 1] - cy) / fy
        return np.stack([(uv[:, 0] - cx - s * y) / fx, y], axis=1)


def load_calibration(option: str, ctx: PluginContext) -> Intrinsics | None:
    """The `calibration` option's camera (None when empty), read by the loader the PnP
    estimators use; stereo-depth also needs the size it was made at, to rescale K."""
    camera = pnp_common.load_calibration(option, ctx, NAME)
    if camera is None:
        return None
    if camera.image_size is None:
        raise PluginError(f"{NAME}: calibration {ctx.resolve(option)} has no image_size "
                          "[width, height], needed to rescale K to the frames")
    return Intrinsics(camera.K, camera.dist, camera.image_size)


class StereoDepthEstimator:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.opts = options
        self._calibration = load_calibration(options["calibration"], ctx)
        self._scaled: Intrinsics | None = None
        self._warned_no_depth = False

    def _intrinsics(self, frame: Frame) -> Intrinsics:
        h, w = frame.image.shape[:2]
        if self._calibration is not None:
            if self._scaled is None or self._scaled.image_size != (w, h):
                self._scaled = self._calibration.scaled_to(w, h)
            return self._scaled
        if frame.intrinsics is None:
            raise PluginError("stereo-depth: no intrinsics: set calibration = \"camera.json\" "
                              "or use a source that carries them (depthai)")
        return Intrinsics(frame.intrinsics, None, (w, h))

    def estimate(self, keypoints: Keypoints2D, frame: Frame) -> Points3D:
        out = Points3D(t_ns=keypoints.t_ns, seq=keypoints.seq)
        depth = frame.depth_mm
        if depth is None:
            if not self._warned_no_depth:
                log.warning("stereo-depth: frames carry no depth (enable depth = true on the "
                            "depthai source); no 3D points")
                self._warned_no_depth = True
            return out
        intr = self._intrinsics(frame)
        img_h, img_w = frame.image.shape[:2]
        sx, sy = depth.shape[1] / img_w, depth.shape[0] / img_h
        kept = []  # (name, keypoint, depth mm, quality) of the points with a depth
        for name, kp in keypoints.points.items():
            ud = (kp.u_px + 0.5) * sx - 0.5
            vd = (kp.v_px + 0.5) * sy - 0.5
            sample = self.window_depth(depth, ud, vd)
            if sample is not None:
                kept.append((name, kp, *sample))
        if not kept:
            return out
        rays = intr.normalized(np.array([(kp.u_px, kp.v_px) for _, kp, _, _ in kept]))
        for (name, kp, z_mm, quality), (x, y) in zip(kept, rays):
            key = canonical_name(name)
            out.points[key] = Point3D(key, float(x * z_mm), float(y * z_mm), z_mm,
                                      quality=quality * float(kp.confidence))
        return out

    def window_depth(self, depth: np.ndarray, u: float, v: float) -> tuple[float, float] | None:
        """(median depth in mm, quality in [0, 1]) around (u, v) in depth pixels, or None."""
        col, row = int(round(u)), int(round(v))
        h, w = depth.shape[:2]
        if not (0 <= col < w and 0 <= row < h):
            return None
        r = self.opts["window_px"] // 2
        patch = np.asarray(depth[max(0, row - r):row + r + 1, max(0, col - r):col + r + 1],
                           dtype=float)
        valid = patch[(patch >= self.opts["min_depth_mm"]) & (patch <= self.opts["max_depth_mm"])]
        # The full window is the denominator, so a window clipped by the image edge counts
        # its missing part as invalid.
        fraction = valid.size / float((2 * r + 1) ** 2)
        if valid.size == 0 or fraction < self.opts["min_valid_fraction"]:
            return None
        z = float(np.median(valid))
        inliers = valid[np.abs(valid - z) <= self.opts["max_spread_mm"]]
        agreement = inliers.size / valid.size
        if agreement < MIN_AGREEMENT:
            return None
        return float(np.median(inliers)), fraction * agreement


def _factory(options: dict[str, Any], ctx: PluginContext) -> StereoDepthEstimator:
    w = options["window_px"]
    if w < 1 or w % 2 == 0:
        raise PluginError(f"stereo-depth: window_px must be a positive odd number, not {w}")
    if not 0 < options["min_valid_fraction"] <= 1:
        raise PluginError("stereo-depth: min_valid_fraction must be in (0, 1]")
    if options["max_spread_mm"] <= 0:
        raise PluginError("stereo-depth: max_spread_mm must be positive")
    if not 0 <= options["min_depth_mm"] < options["max_depth_mm"]:
        raise PluginError("stereo-depth: need 0 <= min_depth_mm < max_depth_mm")
    return StereoDepthEstimator(options, ctx)


@hookimpl
def register_estimators(register: Any) -> None:
    register("stereo-depth", _factory, options=OPTIONS, requires=set(),
             summary="3D keypoints from OAK stereo depth aligned to colour (robust window median)")
