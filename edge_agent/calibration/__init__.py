"""Calibration maths: board intrinsics (`board`), laser-pointer hand-eye-workspace calibration
(`laser`, DESIGN §10) and the registration of camera points into the tool-base frame.

When the laser calibration's tool base is the EM transmitter, ``T_base_cam`` maps camera-frame
points (what estimators return) into the EM frame, so camera and EM trajectories can be compared
point by point instead of only through frame-free quantities (aperture, speed).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..types import Point3D, Points3D


def base_transform(calibration: dict[str, Any]) -> np.ndarray:
    """``T_base_cam`` (4×4, ``x_base = R x_cam + t``) from a laser calibration result as
    written by ``calibrate laser`` (or as stored in the calibrations table)."""
    if "T_base_cam" in calibration:
        T = np.asarray(calibration["T_base_cam"], dtype=float)
    else:
        try:
            refined = calibration["refined"]
            T = np.eye(4)
            T[:3, :3] = np.asarray(refined["R_BC"], dtype=float)
            T[:3, 3] = np.asarray(refined["cam_t_mm"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise ValueError("not a laser calibration: needs T_base_cam or refined.R_BC and "
                             "refined.cam_t_mm") from None
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("T_base_cam must be a 4×4 rigid transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise ValueError("T_base_cam: the rotation part is not a rotation")
    return T


def camera_to_base(points_mm: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) or (3,), mm, into the base (e.g. EM transmitter) frame."""
    p = np.asarray(points_mm, dtype=float)
    T = np.asarray(T_base_cam, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def points3d_to_base(points: Points3D, T_base_cam: np.ndarray) -> Points3D:
    """An estimator's Points3D expressed in the base frame (quality kept)."""
    out = Points3D(t_ns=points.t_ns, seq=points.seq)
    for name, pt in points.points.items():
        x, y, z = camera_to_base(pt.as_array(), T_base_cam)
        out.points[name] = Point3D(name, float(x), float(y), float(z), pt.quality)
    return out


__all__ = ["base_transform", "camera_to_base", "points3d_to_base"]
