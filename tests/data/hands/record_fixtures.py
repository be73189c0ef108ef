"""Record `mediapipe_fixtures.json`: what the real MediaPipe Hands finds in the photos here.

Run once, in a throwaway environment that has mediapipe (docs/mediapipe.md):

    python -m venv /tmp/mp && /tmp/mp/bin/pip install mediapipe==0.10.14
    /tmp/mp/bin/python tests/data/hands/record_fixtures.py

It talks to mediapipe directly, not through the `mediapipe-hands` plugin, so the fixtures
are a reference for that plugin too. Every photo is processed on its own graph in
static-image mode (palm detection on each image), with both models, and everything MediaPipe
returns is kept: normalised landmarks, their pixel position in the core's convention
(`u_px = x * width`, OpenCV's pixel coordinate with centres at integers), world landmarks in mm and handedness.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import sys
from pathlib import Path

import cv2

HERE = Path(__file__).resolve().parent
OUT = HERE / "mediapipe_fixtures.json"
MODELS = {"lite": 0, "full": 1}
MAX_HANDS = 2
MIN_DETECTION_CONFIDENCE = 0.5
LANDMARKS = (
    "wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_finger_mcp", "index_finger_pip", "index_finger_dip", "index_finger_tip",
    "middle_finger_mcp", "middle_finger_pip", "middle_finger_dip", "middle_finger_tip",
    "ring_finger_mcp", "ring_finger_pip", "ring_finger_dip", "ring_finger_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def record_image(mp_hands, path: Path, complexity: int) -> list[dict]:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SystemExit(f"{path}: cannot read image")
    height, width = image.shape[:2]
    with mp_hands.Hands(static_image_mode=True, max_num_hands=MAX_HANDS,
                        model_complexity=complexity,
                        min_detection_confidence=MIN_DETECTION_CONFIDENCE) as hands:
        result = hands.process(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    out = []
    for lms, world, handed in zip(result.multi_hand_landmarks or [],
                                  result.multi_hand_world_landmarks or [],
                                  result.multi_handedness or []):
        out.append({
            "handedness": handed.classification[0].label,
            "handedness_score": handed.classification[0].score,
            "landmarks": [
                {"name": name, "x": lm.x, "y": lm.y, "z": lm.z,
                 "u_px": lm.x * width, "v_px": lm.y * height}
                for name, lm in zip(LANDMARKS, lms.landmark)
            ],
            "world_mm": [
                {"name": name, "x_mm": lm.x * 1000.0, "y_mm": lm.y * 1000.0,
                 "z_mm": lm.z * 1000.0}
                for name, lm in zip(LANDMARKS, world.landmark)
            ],
        })
    return out


def main() -> None:
    import mediapipe
    from mediapipe.python.solutions import hands as mp_hands

    package = Path(mediapipe.__file__).parent
    models = {name: sha256(package / rel) for name, rel in {
        "palm_detection_lite": "modules/palm_detection/palm_detection_lite.tflite",
        "palm_detection_full": "modules/palm_detection/palm_detection_full.tflite",
        "hand_landmark_lite": "modules/hand_landmark/hand_landmark_lite.tflite",
        "hand_landmark_full": "modules/hand_landmark/hand_landmark_full.tflite",
    }.items()}
    images = {}
    for path in sorted(HERE.glob("*.jpg")):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        images[path.name] = {
            "sha256": sha256(path),
            "width": image.shape[1],
            "height": image.shape[0],
            "negative": path.name.startswith("neg_"),
            "hands": {model: record_image(mp_hands, path, c) for model, c in MODELS.items()},
        }
        counts = {m: len(h) for m, h in images[path.name]["hands"].items()}
        print(f"{path.name}: hands found {counts}", file=sys.stderr)
    doc = {
        "recorded_with": {
            "mediapipe": importlib.metadata.version("mediapipe"),
            "api": "mediapipe.python.solutions.hands.Hands",
            "static_image_mode": True,
            "max_num_hands": MAX_HANDS,
            "min_detection_confidence": MIN_DETECTION_CONFIDENCE,
            "opencv": cv2.__version__,
            "numpy": importlib.metadata.version("numpy"),
            "python": sys.version.split()[0],
            "model_sha256": models,
        },
        "pixel_convention": "u_px = x * width, v_px = y * height (OpenCV's pixel coordinate, "
                            "centres at integers, DESIGN §4)",
        "images": images,
    }
    OUT.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
