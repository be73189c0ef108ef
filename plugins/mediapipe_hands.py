"""`mediapipe-hands`: Google's own MediaPipe Hands, as the study used it.

It is the reference the `onnx-hands` re-implementation is measured against, and a fallback
when a clinic wants the original pipeline. It uses `mp.solutions.hands` of mediapipe 0.10.14:
the last release that both still has the Solutions API and allows numpy 2 (0.10.15-0.10.21
pin numpy<2; 0.10.30 and later dropped Solutions). Its models are the tflite files inside
that wheel, byte-identical to those `onnx-hands` converts, so the two detectors differ only
in the runtime and our re-implemented pre/post-processing. Why the optional extra installs
cleanly next to the core's OpenCV is explained in docs/mediapipe.md.

`mediapipe` is imported only when a detector is created: importing it costs about a second
and pulls in its graph runtime, which no other plugin needs.

Coordinates: MediaPipe crops with OpenCV at `X = x * width`, OpenCV's pixel coordinate, whose
(0, 0) is the centre of the top-left pixel as the core's (DESIGN §4), hence `u_px = x * width`
(see `hand_common.keypoints`).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import cv2

from edge_agent.hookspecs import hookimpl
from edge_agent.types import HAND_LANDMARKS, Frame, Keypoint2D, Keypoints2D, PluginError

from . import hand_common

MEDIAPIPE_VERSION = "0.10.14"
#: model option → mp.solutions.hands model_complexity
_COMPLEXITY = {"lite": 0, "full": 1}
OPTIONS = hand_common.OPTIONS


def unavailable_reason() -> str | None:
    """Why the detector cannot run here, found without importing mediapipe (it is slow)."""
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or spec.origin is None:
        return (f"needs the optional package mediapipe=={MEDIAPIPE_VERSION}: "
                "pip install 'edge-agent[mediapipe]'")
    solutions = Path(spec.origin).parent / "python" / "solutions" / "hands.py"
    if not solutions.is_file():
        return (f"the installed mediapipe has no mp.solutions.hands; this detector needs "
                f"mediapipe=={MEDIAPIPE_VERSION}: pip install 'edge-agent[mediapipe]'")
    return None


@hookimpl
def register_detectors(register):
    register(
        "mediapipe-hands", MediaPipeHands, options=OPTIONS,
        summary=f"MediaPipe Hands itself (mediapipe {MEDIAPIPE_VERSION}, mp.solutions.hands)",
        unavailable=unavailable_reason(),
        provides={"landmarks21", "world_landmarks"},
    )


class MediaPipeHands:
    """One `mp.solutions.hands.Hands` graph; reports one hand per frame."""

    def __init__(self, options: dict[str, Any], ctx: Any = None) -> None:
        hand_common.check_options(options, "mediapipe-hands")
        reason = unavailable_reason()
        if reason:
            raise PluginError(f"mediapipe-hands: {reason}")
        try:
            from mediapipe.python.solutions import hands as mp_hands
        except Exception as exc:  # noqa: BLE001 - a broken install must be reported, not raised
            raise PluginError(f"mediapipe-hands: cannot import mediapipe: {exc}") from exc
        self.hand = options["hand"]
        self._hands = mp_hands.Hands(
            static_image_mode=not options["tracking"],
            max_num_hands=options["max_hands"],
            model_complexity=_COMPLEXITY[options["model"]],
            min_detection_confidence=options["min_detection_confidence"],
            min_tracking_confidence=options["min_tracking_confidence"],
        )

    def detect(self, frame: Frame) -> Keypoints2D:
        image = frame.image
        hand_common.check_image(image, "mediapipe-hands")
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        result = self._hands.process(rgb)
        hands = _hands_of(result, width=image.shape[1], height=image.shape[0])
        chosen = pick_hand(hands, self.hand)
        out = Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)
        if chosen is None:
            return out
        out.points = chosen["points"]
        out.world_mm = chosen["world_mm"]
        out.hand, out.hand_score = hand_common.SIDE_OF_LABEL[chosen["label"]], chosen["score"]
        return out

    def close(self) -> None:
        self._hands.close()


def _hands_of(result: Any, *, width: int, height: int) -> list[dict[str, Any]]:
    hands = []
    for lms, world, handed in zip(result.multi_hand_landmarks or [],
                                  result.multi_hand_world_landmarks or [],
                                  result.multi_handedness or []):
        normalised = [(lm.x, lm.y) for lm in lms.landmark]
        label = handed.classification[0].label
        hands.append({
            "label": label,
            "score": float(handed.classification[0].score),
            "points": landmarks_to_points(normalised, width=width, height=height),
            "world_mm": {name: (lm.x * 1000.0, lm.y * 1000.0, lm.z * 1000.0)
                         for name, lm in zip(HAND_LANDMARKS, world.landmark)},
        })
    return hands


def landmarks_to_points(normalised: list[tuple[float, float]], *, width: int,
                        height: int) -> dict[str, Keypoint2D]:
    """Normalised MediaPipe landmarks → pixel keypoints (centre-of-pixel convention).

    A point beyond the image gets confidence 0 (`hand_common.keypoints`). The Solutions API
    exposes no per-landmark score, and every hand it returns has passed its presence
    threshold, so points inside the image get confidence 1.
    """
    return hand_common.keypoints(((x * width, y * height) for x, y in normalised),
                                 width=width, height=height, confidence=1.0)


def pick_hand(hands: list[dict[str, Any]], which: str) -> dict[str, Any] | None:
    return hand_common.pick_hand(hands, which,
                                 side=lambda h: hand_common.SIDE_OF_LABEL[h["label"]],
                                 area_px2=lambda h: _bbox_area_px2(h["points"]))


def _bbox_area_px2(points: dict[str, Keypoint2D]) -> float:
    us = [p.u_px for p in points.values()]
    vs = [p.v_px for p in points.values()]
    return (max(us) - min(us)) * (max(vs) - min(vs))
