"""color-markers against the exact image of each ball in the synthetic scene."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.plugins import default_host
from edge_agent.types import MARKER_NAMES, Frame, PluginContext, PluginError
from hil_mocks.synthetic_scene import Scenario


@pytest.fixture(scope="module")
def scene():
    return Scenario(n_trials=1, seed=3)


@pytest.fixture(scope="module")
def provider():
    return default_host().get("detector", "color-markers")


def make(provider, **options):
    return provider.create(options, PluginContext(config_dir=Path("."), data_dir=Path(".")))


def errors(scene, detector, width, height, times):
    centre, radius = [], []
    for i, t in enumerate(times):
        kp = detector.detect(Frame(scene.render(t, width, height), 0, i))
        outlines = scene.outlines_px(t, width, height)
        assert set(kp.points) == set(MARKER_NAMES), t
        for name, o in outlines.items():
            p = kp.points[name]
            assert p.name == name and 0 < p.confidence <= 1
            centre.append(np.hypot(p.u_px - o.centre_u_px, p.v_px - o.centre_v_px))
            radius.append(p.radius_px - o.radius_px)
    return np.array(centre), np.array(radius)


def trial_times(scene, n):
    tr = scene.trials[0]
    return np.linspace(tr.go_s - 0.5, tr.end_s, n)  # rest, reach, grasp, lift, return


def test_centre_and_radius_are_subpixel_at_1280x720(scene, provider):
    centre, radius = errors(scene, make(provider), 1280, 720, trial_times(scene, 14))
    assert centre.max() < 0.08  # px; measured ≈ 0.03
    assert np.abs(radius).mean() < 0.02 and np.abs(radius).max() < 0.06  # measured ≈ 0.005 / 0.02


def test_centre_and_radius_are_subpixel_at_640x480(scene, provider):
    centre, radius = errors(scene, make(provider), 640, 480, trial_times(scene, 14))
    assert centre.max() < 0.15  # measured ≈ 0.06
    assert np.abs(radius).mean() < 0.03 and np.abs(radius).max() < 0.1  # measured ≈ 0.01 / 0.05


def test_greens_are_named_by_proximity_to_the_wrist(scene, provider):
    det = make(provider)
    for i, t in enumerate(trial_times(scene, 6)):
        kp = det.detect(Frame(scene.render(t, 640, 480), 0, i))
        o = scene.outlines_px(t, 640, 480)
        for name in ("dorsum_1", "dorsum_2"):
            assert abs(kp.points[name].u_px - o[name].centre_u_px) < 0.5


def test_greens_keep_their_names_without_the_wrist_and_are_left_out_when_unknown(scene, provider):
    t0 = scene.trials[0].onset_s + 0.3
    det = make(provider)
    det.detect(Frame(scene.render(t0, 640, 480), 0, 0))
    t1 = t0 + 1 / 60
    kp = det.detect(Frame(scene.render(t1, 640, 480, hidden=("wrist",)), 0, 1))
    o = scene.outlines_px(t1, 640, 480)
    assert "wrist" not in kp.points
    assert abs(kp.points["dorsum_1"].u_px - o["dorsum_1"].centre_u_px) < 0.5
    fresh = make(provider).detect(Frame(scene.render(t1, 640, 480, hidden=("wrist",)), 0, 0))
    assert not {"dorsum_1", "dorsum_2", "wrist"} & set(fresh.points)  # not guessed
    assert {"thumb_tip", "index_tip"} <= set(fresh.points)


def test_hidden_ball_is_absent_others_unchanged(scene, provider):
    t = scene.trials[0].onset_s + 0.5
    det = make(provider)
    full = det.detect(Frame(scene.render(t, 1280, 720), 0, 0))
    part = det.detect(Frame(scene.render(t, 1280, 720, hidden=("index_tip",)), 0, 1))
    assert "index_tip" not in part.points and len(part.points) == 4
    for name, p in part.points.items():
        assert abs(p.u_px - full.points[name].u_px) < 0.05


def test_occluded_ball_is_absent(scene, provider):
    t = scene.trials[0].onset_s + 0.5
    img = scene.render(t, 640, 480)
    o = scene.outlines_px(t, 640, 480)["wrist"]
    centre = (int(round(o.centre_u_px)), int(round(o.centre_v_px)))
    cv2.circle(img, centre, int(2 * o.radius_px) + 2, (150, 175, 205), -1)  # a glove fold over it
    kp = make(provider).detect(Frame(img, 0, 0))
    assert "wrist" not in kp.points and "thumb_tip" in kp.points


def test_ball_cut_by_the_image_border_is_absent(scene, provider):
    t = scene.trials[0].onset_s + 0.5
    img = scene.render(t, 1280, 720)
    o = scene.outlines_px(t, 1280, 720)["index_tip"]
    cut = np.ascontiguousarray(img[:, : int(o.centre_u_px)])  # right border through the red ball
    kp = make(provider).detect(Frame(cut, 0, 0))
    assert "index_tip" not in kp.points and "wrist" in kp.points


def test_a_frame_without_the_glove_gives_no_points(scene, provider):
    img = scene.render(3.0, 640, 480, hidden=MARKER_NAMES, draw_hand=False)
    assert make(provider).detect(Frame(img, 7, 3)).points == {}
    hand_only = scene.render(3.0, 640, 480, hidden=MARKER_NAMES)
    assert make(provider).detect(Frame(hand_only, 7, 3)).points == {}


def test_keypoints_carry_the_frame_stamp(scene, provider):
    kp = make(provider).detect(Frame(scene.render(2.0, 320, 240), 123, 9))
    assert (kp.t_ns, kp.seq) == (123, 9)


@pytest.mark.parametrize("options, match", [
    ({"red_hsv": [170, 100, 40]}, "red_hsv"),
    ({"blue_hsv": [95, 100, 40, 200, 255, 255]}, "blue_hsv"),
    ({"min_radius_px": 5, "max_radius_px": 4}, "min_radius_px"),
    ({"search_scale": 0}, "search_scale"),
])
def test_bad_options_are_plugin_errors(provider, options, match):
    with pytest.raises(PluginError, match=match):
        make(provider, **options)

