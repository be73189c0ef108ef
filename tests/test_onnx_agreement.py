"""onnx-hands against MediaPipe itself on real photos, through the plugin interface only.

The reference is `data/hands/mediapipe_fixtures.json`, recorded once from mediapipe 0.10.14
(`record_fixtures.py`), so this runs without mediapipe. Both use the same tflite models, so
what is measured is our re-implementation of MediaPipe's pre- and post-processing. Needs the
provisioned ONNX models (`edge-agent models provision`, done by the set-up and by .ci/run).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.types import Frame, PluginContext

DATA = Path(__file__).parent / "data" / "hands"
FIXTURES = json.loads((DATA / "mediapipe_fixtures.json").read_text())
IMAGES = FIXTURES["images"]
#: Median landmark error, as a fraction of the hand's bounding-box size. The spec (the issue's
#: acceptance bound) is 1 %; measured are 0.009-0.14 % (full, hand_dark the worst), so a
#: second, tighter bound guards against regressions the spec would let through.
MAX_MEDIAN_ERROR = 0.01  # spec
REGRESSION_MEDIAN_ERROR = 0.003  # regression guard, about twice the worst measured
MAX_MEDIAN_WORLD_ERROR_MM = 5.0


PROVIDER = ("detector", "onnx-hands")  # the conftest's `provider` fixture


def test_fixtures_belong_to_these_photos():
    assert FIXTURES["recorded_with"]["mediapipe"] == "0.10.14"
    for name, info in IMAGES.items():
        assert hashlib.sha256((DATA / name).read_bytes()).hexdigest() == info["sha256"], name
    assert sum(1 for i in IMAGES.values() if i["negative"]) >= 3
    assert sum(1 for i in IMAGES.values() if not i["negative"]) >= 5
    assert all(i["hands"]["lite"] and i["hands"]["full"] for i in IMAGES.values() if not i["negative"])


def _detect(provider, model, name):
    if not provider.available:
        pytest.fail(f"onnx-hands is unavailable: {provider.unavailable}")
    ctx = PluginContext(config_dir=DATA, data_dir=DATA)
    det = provider.create({"model": model, "tracking": False, "max_hands": 2}, ctx)
    try:
        return det.detect(Frame(image=cv2.imread(str(DATA / name)), t_ns=0, seq=0))
    finally:
        close = getattr(det, "close", None)
        if close:
            close()


@pytest.mark.parametrize("model", ["lite", "full"])
@pytest.mark.parametrize("name", [n for n, i in IMAGES.items() if not i["negative"]])
def test_landmarks_agree_with_mediapipe(provider, model, name):
    ref = IMAGES[name]["hands"][model][0]
    kp = _detect(provider, model, name)
    assert kp.points, f"{name}: onnx-hands found no hand where mediapipe found one"
    want = np.array([[lm["u_px"], lm["v_px"]] for lm in ref["landmarks"]])
    got = np.array([[kp.points[lm["name"]].u_px, kp.points[lm["name"]].v_px]
                    for lm in ref["landmarks"]])
    bbox_px = float(np.max(want.max(axis=0) - want.min(axis=0)))
    errors = np.linalg.norm(got - want, axis=1) / bbox_px
    what = (f"{name} ({model}): median landmark error {np.median(errors):.3%} of the "
            f"{bbox_px:.0f} px hand, worst {errors.max():.2%}")
    assert np.median(errors) <= MAX_MEDIAN_ERROR, f"{what}: beyond the 1 % spec"
    assert np.median(errors) <= REGRESSION_MEDIAN_ERROR, (
        f"{what}: within the spec but beyond the {REGRESSION_MEDIAN_ERROR:.1%} measured so "
        f"far, a regression")
    assert kp.world_mm is not None
    world_want = np.array([[w["x_mm"], w["y_mm"], w["z_mm"]] for w in ref["world_mm"]])
    world_got = np.array([kp.world_mm[w["name"]] for w in ref["world_mm"]])
    world_err = np.median(np.linalg.norm(world_got - world_want, axis=1))
    assert world_err <= MAX_MEDIAN_WORLD_ERROR_MM, f"{name} ({model}): world {world_err:.1f} mm"
    # MediaPipe's label is for a mirrored selfie: its "Right" is the subject's left hand
    assert kp.hand == {"Right": "left", "Left": "right"}[ref["handedness"]]
    assert kp.hand_score == pytest.approx(ref["handedness_score"], abs=0.05)


@pytest.mark.parametrize("model", ["lite", "full"])
@pytest.mark.parametrize("name", [n for n, i in IMAGES.items() if i["negative"]])
def test_no_hand_where_there_is_none(provider, model, name):
    assert _detect(provider, model, name).points == {}
