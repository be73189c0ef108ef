"""mediapipe-hands: registration and availability everywhere; the real graph where mediapipe is.

The tests marked `needs_mediapipe` run wherever `pip install '.[mediapipe]'` was done and
check the plugin against the fixtures recorded straight from mediapipe (record_fixtures.py),
so a wrong pixel convention or a mixed-up hand would show.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.plugins import PluginUnavailable
from edge_agent.types import HAND_LANDMARKS, Frame, PluginContext, PluginError
from edge_agent_plugins import mediapipe_hands as mph

DATA = Path(__file__).parent / "data" / "hands"
FIXTURES = json.loads((DATA / "mediapipe_fixtures.json").read_text())
HAVE_MEDIAPIPE = mph.unavailable_reason() is None
needs_mediapipe = pytest.mark.skipif(not HAVE_MEDIAPIPE, reason="mediapipe is not installed")


PROVIDER = ("detector", "mediapipe-hands")  # the conftest's `provider` fixture


def test_registers_its_features_and_availability(provider):
    assert provider.provides == {"landmarks21", "world_landmarks"}
    assert provider.available == HAVE_MEDIAPIPE
    if not HAVE_MEDIAPIPE:
        assert "pip install 'edge-agent[mediapipe]'" in provider.unavailable
        with pytest.raises(PluginUnavailable, match="mediapipe"):
            provider.create({}, PluginContext(config_dir=Path("."), data_dir=Path(".")))


def test_a_mediapipe_without_solutions_is_reported(tmp_path, monkeypatch):
    """0.10.30 and later have no mp.solutions: say so instead of failing at the first frame."""
    fake = tmp_path / "mediapipe"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mediapipe", raising=False)
    reason = mph.unavailable_reason()
    assert reason is not None and "no mp.solutions.hands" in reason and "0.10.14" in reason


def test_pixels_follow_the_core_convention():
    """MediaPipe's X = x * width is OpenCV's pixel coordinate (it crops with it), centres at
    integers as the core's: x = 0.5 of 640 is pixel 320 (onnx-hands shows why, exactly)."""
    normalised = [(0.5, 0.5)] * 20 + [(-0.1, 0.5)]
    points = mph.landmarks_to_points(normalised, width=640, height=480)
    assert list(points) == list(HAND_LANDMARKS)
    assert points["wrist"].u_px == pytest.approx(320.0) and points["wrist"].v_px == pytest.approx(240.0)
    assert points["wrist"].confidence == 1.0
    assert points["pinky_tip"].confidence == 0.0  # outside the image: a guess, not a sighting


def _hand(label, size):
    pts = mph.landmarks_to_points([(0.1 + size * i / 20, 0.2 + size * i / 20) for i in range(21)],
                                  width=100, height=100)
    return {"label": label, "score": 0.9, "points": pts, "world_mm": {}}


def test_picks_the_asked_hand_mediapipe_labels_mirrored():
    small_right_label, big_left_label = _hand("Right", 0.2), _hand("Left", 0.6)
    hands = [small_right_label, big_left_label]
    assert mph.pick_hand(hands, "any") is big_left_label
    assert mph.pick_hand(hands, "right") is big_left_label  # MediaPipe's "Left" = subject's right
    assert mph.pick_hand(hands, "left") is small_right_label
    assert mph.pick_hand([big_left_label], "left") is None


def test_takes_the_options_and_defaults_of_onnx_hands(provider):
    from edge_agent_plugins import onnx_hands

    assert provider.defaults() == {k: o.default for k, o in onnx_hands.OPTIONS.items()
                                   if k != "intra_op_threads"}


def test_a_hand_side_needs_both_hands_looked_for(provider):
    with pytest.raises(PluginError, match="hand = 'left' needs max_hands = 2"):
        mph.MediaPipeHands({**provider.defaults(), "hand": "left"}, None)


def test_options_are_the_shared_ones_with_their_bounds(provider):
    """The bounds themselves are tested once, in test_onnx_hands.py."""
    from edge_agent_plugins import hand_common

    assert provider.options == hand_common.OPTIONS
    assert all(provider.options[k] is o for k, o in hand_common.OPTIONS.items())


def test_model_and_hand_are_enumerated_options(provider):
    assert "model must be one of 'lite', 'full'" in provider.options["model"].problem("model", "huge")
    assert "hand must be one of 'any', 'left', 'right'" in provider.options["hand"].problem("hand", "both")


def _frame(name):
    return Frame(image=cv2.imread(str(DATA / name)), t_ns=0, seq=0)


@needs_mediapipe
@pytest.mark.slow
@pytest.mark.parametrize("model", ["lite", "full"])
def test_matches_the_recorded_mediapipe_landmarks(provider, model):
    ctx = PluginContext(config_dir=DATA, data_dir=DATA)
    for name, info in FIXTURES["images"].items():
        det = provider.create({"model": model, "tracking": False,
                               "max_hands": FIXTURES["recorded_with"]["max_num_hands"]}, ctx)
        try:
            kp = det.detect(_frame(name))
        finally:
            det.close()
        hands = info["hands"][model]
        if not hands:
            assert kp.points == {}, name
            continue
        ref = hands[0]["landmarks"]
        got = np.array([[kp.points[lm["name"]].u_px, kp.points[lm["name"]].v_px] for lm in ref])
        want = np.array([[lm["u_px"], lm["v_px"]] for lm in ref])
        assert np.abs(got - want).max() < 0.5, name
        world = np.array([kp.world_mm[w["name"]] for w in hands[0]["world_mm"]])
        assert np.abs(world - [[w["x_mm"], w["y_mm"], w["z_mm"]] for w in hands[0]["world_mm"]]).max() < 0.5
        assert kp.hand == {"Right": "left", "Left": "right"}[hands[0]["handedness"]], name
        assert kp.hand_score == pytest.approx(hands[0]["handedness_score"], abs=1e-4), name


@needs_mediapipe
@pytest.mark.slow
def test_tracking_mode_keeps_the_hand_over_frames(provider):
    det = provider.create({"model": "lite", "tracking": True}, PluginContext(config_dir=DATA, data_dir=DATA))
    try:
        frame = _frame("hand_side_src.jpg")
        found = [bool(det.detect(frame).points) for _ in range(5)]
        assert all(found)
    finally:
        det.close()
