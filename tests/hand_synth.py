"""A synthetic adult right hand: 21 MediaPipe landmarks in mm, posed and projected by a known K.

Built joint by joint from palm points and phalanx lengths (adult averages) with chosen
flexion angles, so the estimator tests know the truth in the camera frame exactly.
Hand frame: origin at the wrist, +y towards the middle knuckle, +x towards the thumb side,
+z out of the palm.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge_agent.types import HAND_LANDMARKS, Frame, Keypoint2D, Keypoints2D

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)

PALM_MM = {
    "wrist": (0.0, 0.0, 0.0),
    "thumb_cmc": (20.0, 22.0, 6.0),
    "index_finger_mcp": (22.0, 82.0, 0.0),
    "middle_finger_mcp": (2.0, 86.0, 0.0),
    "ring_finger_mcp": (-17.0, 81.0, 0.0),
    "pinky_mcp": (-34.0, 72.0, 0.0),
}
#: finger: (first joint, base direction in the hand frame, phalanx lengths mm)
DIGITS = {
    "thumb": ("thumb_cmc", (0.62, 0.62, 0.48), (42.0, 32.0, 27.0),
              ("thumb_mcp", "thumb_ip", "thumb_tip")),
    "index_finger": ("index_finger_mcp", (0.12, 1.0, 0.0), (43.0, 25.0, 21.0),
                     ("index_finger_pip", "index_finger_dip", "index_finger_tip")),
    "middle_finger": ("middle_finger_mcp", (0.0, 1.0, 0.0), (47.0, 28.0, 23.0),
                      ("middle_finger_pip", "middle_finger_dip", "middle_finger_tip")),
    "ring_finger": ("ring_finger_mcp", (-0.1, 1.0, 0.0), (44.0, 27.0, 22.0),
                    ("ring_finger_pip", "ring_finger_dip", "ring_finger_tip")),
    "pinky": ("pinky_mcp", (-0.22, 1.0, 0.0), (34.0, 20.0, 19.0),
              ("pinky_pip", "pinky_dip", "pinky_tip")),
}


def hand_model(flexion_deg=None, scale=1.0) -> dict[str, np.ndarray]:
    """The 21 landmarks in the hand frame; `flexion_deg[digit]` gives its three joint angles."""
    flexion_deg = flexion_deg or {}
    pts = {n: np.array(p) * scale for n, p in PALM_MM.items()}
    for digit, (base, direction, lengths, joints) in DIGITS.items():
        d = np.array(direction, dtype=float)
        d /= np.linalg.norm(d)
        axis = np.cross(d, [0.0, 0.0, 1.0])
        axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else np.array([1.0, 0, 0])
        angles = flexion_deg.get(digit, (10.0, 15.0, 10.0))
        p, cum = pts[base], 0.0
        for name, length, angle in zip(joints, lengths, angles):
            cum += np.radians(angle)
            R, _ = cv2.Rodrigues(axis * cum)  # towards +z: flexion closes the hand
            p = p + scale * length * (R @ d)
            pts[name] = p
    return {n: pts[n] for n in HAND_LANDMARKS}


def pose(rvec=(0.25, -0.15, 0.6), t_mm=(20.0, -30.0, 450.0)):
    R, _ = cv2.Rodrigues(np.array(rvec, dtype=float))
    return R, np.array(t_mm, dtype=float)


def in_camera(model: dict[str, np.ndarray], R, t) -> dict[str, np.ndarray]:
    return {n: R @ p + t for n, p in model.items()}


def project(points_cam: dict[str, np.ndarray], K=K, dist=None) -> dict[str, np.ndarray]:
    names = list(points_cam)
    obj = np.array([points_cam[n] for n in names]).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K,
                              np.zeros(5) if dist is None else np.asarray(dist, dtype=float))
    return dict(zip(names, px.reshape(-1, 2)))


def keypoints(pixels: dict[str, np.ndarray], *, noise_px=0.0, seed=0, world_mm=None,
              confidence=None) -> Keypoints2D:
    rng = np.random.default_rng(seed)
    confidence = confidence or {}
    kp = Keypoints2D(t_ns=1_000, seq=7)
    for name, (u, v) in pixels.items():
        du, dv = rng.normal(0.0, noise_px, 2) if noise_px else (0.0, 0.0)
        kp.points[name] = Keypoint2D(name, float(u + du), float(v + dv),
                                     confidence.get(name, 1.0))
    if world_mm is not None:
        kp.world_mm = {n: tuple(float(c) for c in p) for n, p in world_mm.items()}
    return kp


def frame(intrinsics=None) -> Frame:
    return Frame(image=np.zeros((SIZE[1], SIZE[0], 3), np.uint8), t_ns=1_000, seq=7,
                 intrinsics=intrinsics)


def write_calibration(path, K=K, dist=(0.0, 0.0, 0.0, 0.0, 0.0), size=SIZE):
    import json

    path.write_text(json.dumps({"image_size": list(size), "K": np.asarray(K).tolist(),
                                "dist": list(dist), "rms_px": 0.2, "per_view_rms_px": [0.2]}))
    return path
