"""hand-pnp on synthetic hands: a known 3D hand projected through a known K, with noise."""

from __future__ import annotations

import numpy as np
import pytest

import hand_synth as hs
from edge_agent.types import PluginContext, PluginError


PROVIDER = ("estimator", "hand-pnp")  # the conftest's `provider` fixture


def make(provider, tmp_path, **options):
    ctx = PluginContext(config_dir=tmp_path, data_dir=tmp_path)
    if "calibration" not in options:
        hs.write_calibration(tmp_path / "camera.json")
        options["calibration"] = "camera.json"  # relative: resolved against config_dir
    return provider.create(options, ctx)


def world_like_mediapipe(model, noise_mm, seed=1):
    """World landmarks as the network gives them: centred on the hand, a little off."""
    centre = np.mean([model[n] for n in ("wrist", "index_finger_mcp", "pinky_mcp")], axis=0)
    rng = np.random.default_rng(seed)
    return {n: p - centre + rng.normal(0.0, noise_mm, 3) for n, p in model.items()}


def scene(noise_px=0.5, noise_mm=0.5, confidence=None, rvec=(0.25, -0.15, 0.6),
          t_mm=(20.0, -30.0, 450.0), dist=None):
    model = hs.hand_model({"thumb": (15, 20, 15), "index_finger": (25, 35, 20)})
    R, t = hs.pose(rvec, t_mm)
    truth = hs.in_camera(model, R, t)
    kp = hs.keypoints(hs.project(truth, dist=dist), noise_px=noise_px,
                      world_mm=world_like_mediapipe(model, noise_mm), confidence=confidence)
    return kp, truth


def test_registered_with_the_features_it_needs(provider):
    assert provider.requires == {"landmarks21", "world_landmarks"}
    assert provider.available


@pytest.mark.parametrize("t_mm", [(20.0, -30.0, 450.0), (-120.0, 60.0, 700.0)])
@pytest.mark.parametrize("noise_mm, bound_mm", [(0.0, 3.0), (1.0, 10.0)])
def test_recovers_the_hand(provider, tmp_path, t_mm, noise_mm, bound_mm):
    """0.5 px landmark noise alone costs < 3 mm; 1 mm of noise on the network's world
    landmarks (its hand model) goes straight into the depth, so up to 10 mm."""
    est = make(provider, tmp_path)
    kp, truth = scene(t_mm=t_mm, noise_mm=noise_mm)
    out = est.estimate(kp, hs.frame())
    assert {"thumb_tip", "index_tip", "wrist"} <= set(out.points)
    assert len(out.points) == 21
    for name, p in out.points.items():
        true_name = "index_finger_tip" if name == "index_tip" else name
        err = np.linalg.norm(p.as_array() - truth[true_name])
        assert err < bound_mm, f"{name}: {err:.1f} mm"
        assert 0.5 < p.quality <= 1.0
    aperture = np.linalg.norm(out.points["thumb_tip"].as_array() - out.points["index_tip"].as_array())
    true_aperture = np.linalg.norm(truth["thumb_tip"] - truth["index_finger_tip"])
    assert abs(aperture - true_aperture) < bound_mm / 2


def test_uses_the_lens_distortion_of_the_calibration(provider, tmp_path):
    dist = (-0.28, 0.09, 0.001, -0.0005, 0.0)
    hs.write_calibration(tmp_path / "distorted.json", dist=dist)
    est = make(provider, tmp_path, calibration="distorted.json")
    kp, truth = scene(noise_px=0.3, t_mm=(150.0, 100.0, 450.0), dist=dist)
    out = est.estimate(kp, hs.frame())
    assert np.linalg.norm(out.points["index_tip"].as_array() - truth["index_finger_tip"]) < 5.0


def test_low_confidence_landmarks_are_left_out_not_placed(provider, tmp_path):
    est = make(provider, tmp_path)
    kp, truth = scene(confidence={"wrist": 0.1, "thumb_tip": 0.0})
    out = est.estimate(kp, hs.frame())
    assert "wrist" not in out.points and "thumb_tip" not in out.points
    assert np.linalg.norm(out.points["index_tip"].as_array() - truth["index_finger_tip"]) < 5.0


def test_a_wild_landmark_is_dropped_and_the_rest_still_fit(provider, tmp_path):
    est = make(provider, tmp_path)
    kp, truth = scene()
    kp.points["pinky_tip"].u_px += 60.0
    out = est.estimate(kp, hs.frame())
    assert "pinky_tip" not in out.points
    assert np.linalg.norm(out.points["wrist"].as_array() - truth["wrist"]) < 5.0


def test_too_few_landmarks_or_no_hand_give_no_points(provider, tmp_path):
    est = make(provider, tmp_path)
    kp, _ = scene()
    for name in list(kp.points)[5:]:
        kp.points[name].confidence = 0.0
    assert est.estimate(kp, hs.frame()).points == {}
    kp, _ = scene()
    kp.world_mm = None
    assert est.estimate(kp, hs.frame()).points == {}


def test_a_bad_fit_gives_no_points(provider, tmp_path):
    est = make(provider, tmp_path, max_rms_px=2.0)
    kp, _ = scene(noise_px=4.0)
    assert est.estimate(kp, hs.frame()).points == {}


def test_quality_falls_with_the_reprojection_error(provider, tmp_path):
    est = make(provider, tmp_path)
    clean = est.estimate(scene(noise_px=0.2)[0], hs.frame())
    noisy = est.estimate(scene(noise_px=3.0)[0], hs.frame())
    assert noisy.points["wrist"].quality < clean.points["wrist"].quality


def test_frame_intrinsics_serve_when_no_calibration_is_given(provider, tmp_path):
    est = make(provider, tmp_path, calibration="")
    kp, truth = scene()
    out = est.estimate(kp, hs.frame(intrinsics=hs.K))
    assert np.linalg.norm(out.points["wrist"].as_array() - truth["wrist"]) < 5.0
    with pytest.raises(PluginError, match="needs a camera calibration"):
        est.estimate(kp, hs.frame())


def test_calibration_errors_are_clear(provider, tmp_path):
    with pytest.raises(PluginError, match=r"calibration file .*nope\.json does not exist"):
        make(provider, tmp_path, calibration="nope.json")
    (tmp_path / "bad.json").write_text('{"K": [[1, 0], [0, 1]]}')
    with pytest.raises(PluginError, match="K must be a 3×3"):
        make(provider, tmp_path, calibration="bad.json")
    hs.write_calibration(tmp_path / "hd.json", size=(1280, 720))
    est = make(provider, tmp_path, calibration="hd.json")
    with pytest.raises(PluginError, match="1280×720 images but the frames are 640×480"):
        est.estimate(scene()[0], hs.frame())
