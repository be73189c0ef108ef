"""What the `onnx-hands` and `mediapipe-hands` detectors share, so they swap by one config line.

Both run MediaPipe Hands' models and report one hand per frame the same way: the same
options with the same defaults and checks, the same BGR input, MediaPipe's image coordinates
as the core's pixels (DESIGN §4: `u_px = X = x * width`, OpenCV's pixel
centres), a landmark extrapolated beyond the image given confidence 0, and MediaPipe's
mirrored handedness label turned into the subject's hand. A plugin-side module: the core
never imports it.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Sequence, TypeVar

import numpy as np

from edge_agent.plugins import Option
from edge_agent.types import HAND_LANDMARKS, Keypoint2D, PluginError

MODELS = ("lite", "full")
HANDS = ("any", "left", "right")

#: MediaPipe labels handedness as if the image were a mirrored selfie; our cameras are not
#: mirrored, so its "Left" is the subject's right hand. Label → the subject's hand.
SIDE_OF_LABEL = {"Left": "right", "Right": "left"}

#: The options both detectors take, with the same defaults.
OPTIONS = {
    "model": Option(str, "lite", "palm and landmark models: lite (fast) or full",
                    choices=MODELS),
    "max_hands": Option(int, 1, "hands looked for at once; the one reported is chosen by "
                                "`hand`", at_least=1),
    "tracking": Option(bool, True, "reuse the last frame's landmarks as the next ROI; false "
                                   "runs palm detection on every frame"),
    "min_detection_confidence": Option(float, 0.5, "palm detection score threshold",
                                       at_least=0, at_most=1),
    "min_tracking_confidence": Option(float, 0.5, "hand presence threshold: below it the hand "
                                                  "is dropped and palm detection runs again",
                                      at_least=0, at_most=1),
    "hand": Option(str, "any", "which hand to report: any (the largest), left or right (the "
                               "subject's, camera image not mirrored)", choices=HANDS),
}


def check_options(options: dict[str, Any], owner: str) -> None:
    """The check across the shared options (each one's type, choices and bounds are checked
    by the host)."""
    if options["hand"] != "any" and options["max_hands"] < 2:
        # with one hand looked for, the other hand may be the one found, and then dropped
        raise PluginError(f"{owner}: hand = {options['hand']!r} needs max_hands = 2, so that "
                          f"both hands are looked for and the {options['hand']} one is kept")


Hand = TypeVar("Hand")


def pick_hand(hands: Sequence[Hand], which: str, *, side: Callable[[Hand], str],
              area_px2: Callable[[Hand], float]) -> Hand | None:
    """The hand to report: of the wanted side, the largest in the image (nearest the camera)."""
    if which != "any":
        hands = [h for h in hands if side(h) == which]
    if len(hands) < 2:  # the usual frame: no area to compute
        return hands[0] if hands else None
    return max(hands, key=area_px2)


def check_image(image: np.ndarray, owner: str) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise PluginError(f"{owner}: expected an H×W×3 uint8 BGR image, got "
                          f"{image.dtype} {image.shape}")


def keypoints(landmarks: Iterable[tuple[float, float]], *, width: int, height: int,
              confidence: float) -> dict[str, Keypoint2D]:
    """The 21 landmarks, in MediaPipe's image px (`X = x * width`), as the core's keypoints.

    MediaPipe crops with OpenCV straight from `X`, so `X` is OpenCV's pixel coordinate, whose
    (0, 0) is the centre of the top-left pixel as in DESIGN §4: `u_px = X`. (Turning an image
    by 180° and its ROI with it gives the identical crop and `X' = W - 1 - X` exactly, which
    only that reading makes a turn of the reported points too.)

    MediaPipe extrapolates landmarks beyond the image border (a wrist cut off by the frame);
    such a point gets confidence 0 so that estimators leave it out instead of trusting a
    guess. The others get `confidence`.
    """
    points = {}
    for name, (x, y) in zip(HAND_LANDMARKS, landmarks):
        u_px, v_px = float(x), float(y)
        inside = -0.5 <= u_px <= width - 0.5 and -0.5 <= v_px <= height - 0.5
        points[name] = Keypoint2D(name, u_px, v_px, confidence if inside else 0.0)
    return points
