"""Camera model and PnP helpers shared by the `hand-pnp` and `finger-pnp` estimators.

Both need the same three things: the camera calibration (DESIGN §8 JSON, or the intrinsics a
source put on the frame), the landmarks a detector was confident about, and a PnP whose
quality can be read from its reprojection error. Keeping them here keeps the two estimators'
rules identical: a point whose own landmark was not seen well is never output.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from edge_agent.plugins import Option
from edge_agent.types import Frame, Keypoints2D, PluginContext, PluginError

#: The option `load_calibration` reads, for every estimator that takes a camera calibration.
CALIBRATION_OPTION = Option(str, "", "camera calibration JSON (relative to the config file, "
                                     "DESIGN §8); empty: use the intrinsics the source gives "
                                     "with each frame")

#: The options both PnP estimators take, with the same meaning and defaults; `check_common`
#: checks them.
COMMON_OPTIONS = {
    "calibration": CALIBRATION_OPTION,
    "min_confidence": Option(float, 0.5, "landmarks below this confidence are not used"),
    "tolerance_px": Option(float, 4.0, "RMS reprojection error of the pose fit at which "
                                       "quality halves"),
    "max_rms_px": Option(float, 15.0, "give no points when the pose fit is worse than this"),
}


@dataclass(frozen=True)
class Camera:
    K: np.ndarray  # 3×3, px
    dist: np.ndarray  # OpenCV order k1, k2, p1, p2, k3
    image_size: tuple[int, int] | None  # (w, h) the calibration was made at; None if unknown


def load_calibration(option: str, ctx: PluginContext, owner: str) -> Camera | None:
    """The camera of the `calibration` option, or None when the option is empty.

    Errors name the file and what is wrong with it, since this is what a clinician sees.
    """
    if not option:
        return None
    path = ctx.resolve(option)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PluginError(f"{owner}: calibration file {path} does not exist "
                          "(make one with `edge-agent calibrate chessboard`)") from None
    except OSError as exc:
        raise PluginError(f"{owner}: cannot read calibration {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise PluginError(f"{owner}: calibration {path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise PluginError(f"{owner}: calibration {path} must be a JSON object")
    try:
        K = np.asarray(data["K"], dtype=float)
    except KeyError:
        raise PluginError(f"{owner}: calibration {path} has no K") from None
    except (TypeError, ValueError):
        raise PluginError(f"{owner}: calibration {path}: K must be a 3×3 matrix of numbers") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PluginError(f"{owner}: calibration {path}: K must be a 3×3 matrix with positive "
                          "focal lengths")
    try:
        dist = np.asarray(data.get("dist", [0.0] * 5), dtype=float).ravel()
    except (TypeError, ValueError):
        raise PluginError(f"{owner}: calibration {path}: dist must be a list of numbers") from None
    if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise PluginError(f"{owner}: calibration {path}: dist must hold 4, 5, 8, 12 or 14 "
                          "finite numbers (OpenCV order k1, k2, p1, p2, k3)")
    size = data.get("image_size")
    if size is not None:
        if (not isinstance(size, list) or len(size) != 2
                or not all(isinstance(v, int) and v > 0 for v in size)):
            raise PluginError(f"{owner}: calibration {path}: image_size must be [width, height]")
        size = (size[0], size[1])
    return Camera(K=K, dist=dist, image_size=size)


def camera_for(frame: Frame, calibrated: Camera | None, owner: str) -> Camera:
    """The calibration file's camera (checked against the frame), else the frame's own K."""
    h, w = frame.image.shape[:2]
    if calibrated is not None:
        if calibrated.image_size is not None and calibrated.image_size != (w, h):
            cw, ch = calibrated.image_size
            raise PluginError(f"{owner}: the calibration is for {cw}×{ch} images but the frames "
                              f"are {w}×{h}; calibrate at the resolution you record")
        return calibrated
    if frame.intrinsics is not None:
        return Camera(K=np.asarray(frame.intrinsics, dtype=float), dist=np.zeros(5),
                      image_size=(w, h))
    raise PluginError(f"{owner}: needs a camera calibration: set calibration = \"camera.json\" "
                      "in [estimator] (this source gives no intrinsics)")


def confident(keypoints: Keypoints2D, names: tuple[str, ...], min_confidence: float
              ) -> dict[str, np.ndarray]:
    """Pixel positions of the landmarks in `names` the detector was sure enough about."""
    out = {}
    for name in names:
        kp = keypoints.get(name)
        if (kp is not None and kp.confidence >= min_confidence
                and np.isfinite(kp.u_px) and np.isfinite(kp.v_px)):
            out[name] = np.array([kp.u_px, kp.v_px], dtype=float)
    return out


def solve_pose(object_mm: np.ndarray, image_px: np.ndarray, camera: Camera
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Rigid pose `T_cam_model` of a model seen at `image_px`: (R, t_mm, residuals_px).

    SQPNP finds the global minimum without an initial guess (the hand moves fast, so the last
    pose is a poor start); Levenberg-Marquardt then polishes it. None when OpenCV finds no
    pose or puts the model behind the camera.
    """
    obj, img = _as_cv(object_mm, image_px)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    return _refined(obj, img, camera, rvec, tvec) if ok else None


def planar_pose_candidates(object_mm: np.ndarray, image_px: np.ndarray, planar: np.ndarray,
                           camera: Camera) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Both poses a (nearly) flat model can take, each refined on all its points.

    A flat patch seen from a distance has two poses that reproject almost alike (tilted
    towards or away from the camera); the lower residual is not reliably the true one, so the
    caller judges them with other evidence. `planar` marks the points on the model's z = 0
    plane, which IPPE solves exactly.
    """
    obj, img = _as_cv(object_mm, image_px)
    out = []
    if int(planar.sum()) >= 4:
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj[planar], img[planar], camera.K,
                                                     camera.dist, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            n, rvecs, tvecs = 0, [], []
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            pose = _refined(obj, img, camera, rvec, tvec)
            if pose is not None:
                out.append(pose)
    pose = solve_pose(object_mm, image_px, camera)
    if pose is not None:
        out.append(pose)
    return out


def _as_cv(object_mm: np.ndarray, image_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(object_mm, dtype=np.float64).reshape(-1, 1, 3),
            np.ascontiguousarray(image_px, dtype=np.float64).reshape(-1, 1, 2))


def _refined(obj, img, camera, rvec, tvec):
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec.copy(), tvec.copy())
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if np.any(obj.reshape(-1, 3) @ R.T[:, 2] + t[2] <= 0):
        return None
    projected, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    residuals = np.linalg.norm(projected.reshape(-1, 2) - img.reshape(-1, 2), axis=1)
    return R, t, residuals


def fit_quality(rms_px: float, tolerance_px: float) -> float:
    """1 for a perfect fit, 0.5 when the RMS reprojection error equals the tolerance."""
    return 1.0 / (1.0 + (rms_px / tolerance_px) ** 2)


def check_positive(options: dict[str, Any], keys: tuple[str, ...], owner: str) -> None:
    for key in keys:
        if not options[key] > 0:
            raise PluginError(f"{owner}: {key} must be positive, not {options[key]!r}")


def check_common(options: dict[str, Any], owner: str) -> None:
    """The range checks of `COMMON_OPTIONS`."""
    check_positive(options, ("tolerance_px", "max_rms_px"), owner)
    if not 0.0 <= options["min_confidence"] <= 1.0:
        raise PluginError(f"{owner}: min_confidence must be within [0, 1]")
