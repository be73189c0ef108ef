"""A short clip of a real hand photo moving like a reach, for the learned-detector demo.

The synthetic scene draws a marker glove, which a landmark detector cannot be judged on; this
clip gives `onnx-hands`/`mediapipe-hands` a real hand (an OpenCV tutorial photo, see
`data/hands/README.md`) that translates across the frame after each GO and comes back, so the
whole pipeline (detector, hand-pnp, kinematics, metrics) runs on real image content. It has no
metric ground truth: a photo moved in the image plane is not a calibrated 3D hand.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hil_mocks.synthetic_scene import Scenario, min_jerk

PHOTO = Path(__file__).parent / "data" / "hands" / "hand_dark.jpg"
#: Height of the hand in the clip (px) and its resting centre as a fraction of the frame.
HAND_HEIGHT_PX = 300
REST_AT = (0.35, 0.5)


def build_clip(video: Path, *, period_s: float, first_go_s: float, fps: float = 60.0,
               size: tuple[int, int] = (640, 480), reach_px: float = 120.0,
               reaction_s: float = 0.35, reach_s: float = 0.9, back_at_s: float = 3.0) -> Path:
    """Write `video` (MJPG AVI) and `<video stem>.timestamps.csv` covering one period, so a
    looping replay repeats the movement every `period_s` with the GO at `first_go_s`."""
    photo = cv2.imread(str(PHOTO))
    if photo is None:
        raise FileNotFoundError(f"{PHOTO}: the demo's hand photo is missing")
    scale = HAND_HEIGHT_PX / photo.shape[0]
    photo = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    canvas = np.zeros((size[1], size[0], 3), np.uint8)  # the photo's own black background
    x0 = int(REST_AT[0] * size[0] - photo.shape[1] / 2)
    y0 = int(REST_AT[1] * size[1] - photo.shape[0] / 2)
    canvas[y0:y0 + photo.shape[0], x0:x0 + photo.shape[1]] = photo
    n = int(round(period_s * fps))
    t = np.arange(n) / fps
    phase = (t - first_go_s) % period_s
    out_s, _ = min_jerk((phase - reaction_s) / reach_s)
    back_s, _ = min_jerk((phase - back_at_s) / reach_s)
    dx = reach_px * (out_s - back_s)
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    try:
        for shift in dx:
            m = np.float32([[1, 0, shift], [0, 1, 0.25 * shift]])
            writer.write(cv2.warpAffine(canvas, m, size, borderMode=cv2.BORDER_CONSTANT))
    finally:
        writer.release()
    csv = video.with_suffix(".timestamps.csv")
    csv.write_text("frame,t_ns\n" + "".join(f"{i},{int(round(i * 1e9 / fps))}\n" for i in range(n)))
    return video


def camera_calibration(width: int, height: int) -> dict:
    """A plausible webcam (camera JSON of DESIGN §8), the synthetic scene's 60° one: the
    photo's real camera is unknown, so no fit error and no table pose."""
    return {"image_size": [width, height], "K": Scenario.intrinsics(width, height).tolist(),
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "rms_px": None, "per_view_rms_px": []}
