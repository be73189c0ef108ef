"""The `stereo-depth` estimator: back-projection, the robust window, missing points, and
intrinsics from the frame or a calibration file; and end to end on the emulated OAK."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.config import check_pair
from edge_agent.types import Frame, Keypoint2D, Keypoints2D, PluginContext, PluginError
from edge_agent_plugins import stereo_depth as sd

K = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])


def _est(tmp_path=None, **over):
    opts = {k: o.default for k, o in sd.OPTIONS.items()}
    opts.update(over)
    return sd._factory(opts, PluginContext(config_dir=tmp_path or Path("."), data_dir=Path(".")))


def _frame(depth, K=K, size=(640, 480)):
    w, h = size
    return Frame(image=np.zeros((h, w, 3), np.uint8), t_ns=5, seq=9, depth_mm=depth, intrinsics=K)


def _kps(**points):
    return Keypoints2D(5, 9, {n: Keypoint2D(n, u, v, c) for n, (u, v, c) in points.items()})


def test_back_projection_of_a_plane():
    depth = np.full((480, 640), 800, np.uint16)
    out = _est().estimate(_kps(wrist=(319.5, 239.5, 1.0), thumb_tip=(419.5, 137.5, 0.5)),
                          _frame(depth))
    w, t = out.points["wrist"], out.points["thumb_tip"]
    assert (w.x_mm, w.y_mm, w.z_mm, w.quality) == (0.0, 0.0, 800.0, 1.0)
    assert t.x_mm == pytest.approx(100 / 500 * 800)
    assert t.y_mm == pytest.approx(-102 / 510 * 800)
    assert t.quality == pytest.approx(0.5)  # the detector's confidence carries through
    assert (out.t_ns, out.seq) == (5, 9)


def test_clinical_alias_and_points_off_the_image():
    depth = np.full((480, 640), 700, np.uint16)
    out = _est().estimate(_kps(index_finger_tip=(100, 100, 1.0), pinky_tip=(700, 100, 1.0)),
                          _frame(depth))
    assert set(out.points) == {"index_tip"}


def test_invalid_depth_means_missing_and_sparse_windows_are_left_out():
    depth = np.zeros((480, 640), np.uint16)
    depth[100:105, 200:205] = 900  # 25 pixels; the 5x5 window at (202, 102) is all valid
    depth[300, 300] = 900  # one valid pixel out of 25
    out = _est().estimate(_kps(a=(202, 102, 1.0), b=(300, 300, 1.0), c=(500, 400, 1.0)),
                          _frame(depth))
    assert set(out.points) == {"a"}
    assert out.points["a"].z_mm == 900


def test_valid_fraction_threshold_is_exact():
    est = _est(window_px=5, min_valid_fraction=0.3)
    depth = np.zeros((20, 20), np.uint16)
    depth[8:10, 8:12] = 900  # 8 valid pixels in the 5x5 window centred at (10, 10)
    z, q = est.window_depth(depth, 10, 10)
    assert z == 900 and q == pytest.approx(8 / 25)
    depth[9, 11] = 0  # 7 of 25 < 0.3
    assert est.window_depth(depth, 10, 10) is None


def test_median_ignores_outliers_and_out_of_range_depths():
    depth = np.full((40, 40), 600, np.uint16)
    depth[18, 18] = 4000  # a speckle behind
    depth[19, 21] = 50  # nearer than min_depth_mm: invalid
    depth[21, 19] = 9000  # beyond max_depth_mm: invalid
    z, q = _est().window_depth(depth, 20, 20)
    assert z == 600
    assert q == pytest.approx(23 / 25 * 22 / 23)  # valid share × share agreeing with the median


def test_a_window_straddling_a_depth_edge_is_left_out():
    depth = np.full((40, 40), 500, np.uint16)
    depth[:, 20:] = 1500  # fingertip over the table edge: 10 pixels near, 15 far
    assert _est().window_depth(depth, 20, 20) is None
    depth[:, 22:] = 1500
    depth[:, 20:22] = 500  # 20 near, 5 far: most of the window agrees
    assert _est().window_depth(depth, 20, 20) == (500, pytest.approx(20 / 25))
    assert _est().window_depth(depth, 10, 20)[0] == 500


def test_window_clipped_by_the_image_edge_counts_the_missing_part():
    depth = np.full((40, 40), 700, np.uint16)
    z, q = _est().window_depth(depth, 0, 0)  # 3x3 of the 5x5 window is inside
    assert z == 700 and q == pytest.approx(9 / 25)


def test_depth_at_another_resolution_is_sampled_at_the_same_place():
    depth = np.zeros((240, 320), np.uint16)
    depth[100:106, 200:206] = 777  # around depth pixel (202.5, 102.5)
    out = _est().estimate(_kps(wrist=(405.5, 205.5, 1.0)), _frame(depth))
    assert out.points["wrist"].z_mm == 777


def test_no_depth_gives_no_points_and_no_intrinsics_is_an_error(caplog):
    with caplog.at_level("WARNING"):
        out = _est().estimate(_kps(wrist=(1, 1, 1.0)), _frame(None))
    assert out.points == {} and "frames carry no depth" in caplog.text
    with pytest.raises(PluginError, match="no intrinsics"):
        _est().estimate(_kps(wrist=(1, 1, 1.0)), _frame(np.ones((480, 640), np.uint16), K=None))


def _write_cal(tmp_path, K, size, dist=(0, 0, 0, 0, 0)):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"image_size": list(size), "K": np.asarray(K).tolist(),
                                "dist": list(dist), "rms_px": 0.2, "per_view_rms_px": [0.2]}))
    return path


def test_calibration_file_wins_over_frame_intrinsics_and_is_rescaled(tmp_path):
    K_full = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    _write_cal(tmp_path, K_full, (1280, 720))
    est = _est(tmp_path, calibration="camera.json")  # relative to the config folder
    depth = np.full((360, 640), 1000, np.uint16)
    wrong_K = np.array([[50.0, 0, 10], [0, 50.0, 10], [0, 0, 1]])
    out = est.estimate(_kps(p=(419.5, 179.5, 1.0)), _frame(depth, K=wrong_K, size=(640, 360)))
    # at 640x360: fx = 500, cx = (639.5 + 0.5) / 2 - 0.5 = 319.5
    assert out.points["p"].x_mm == pytest.approx(100 / 500 * 1000)
    assert out.points["p"].y_mm == pytest.approx(0.0)


def test_calibration_distortion_is_undone(tmp_path):
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    _write_cal(tmp_path, K, (640, 480), dist)
    est = _est(tmp_path, calibration=str(tmp_path / "camera.json"))
    X = np.array([[120.0, -80.0, 750.0], [-200.0, 150.0, 750.0], [10.0, 20.0, 750.0]])
    uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    depth = np.full((480, 640), 750, np.uint16)
    # a point off the depth map between them: the others are undistorted together, in order
    kps = _kps(a=(*uv[0, 0], 1.0), off=(-50.0, -50.0, 1.0), b=(*uv[1, 0], 1.0), c=(*uv[2, 0], 1.0))
    points = est.estimate(kps, _frame(depth)).points
    assert list(points) == ["a", "b", "c"]
    for name, want in zip("abc", X):
        p = points[name]
        np.testing.assert_allclose([p.x_mm, p.y_mm, p.z_mm], want, atol=0.05)


@pytest.mark.parametrize("content, message", [
    ("{not json", "is not valid JSON"),
    (json.dumps({"K": [[1, 0], [0, 1]], "image_size": [640, 480]}), "K must be a 3×3 matrix"),
    (json.dumps({"K": [[500, 0, 319.5], [0, float("nan"), 239.5], [0, 0, 1]],
                 "image_size": [640, 480]}), "K must be a 3×3 matrix"),
    (json.dumps({"image_size": [640, 480]}), "has no K"),
    (json.dumps({"K": K.tolist()}), "has no image_size"),
    (json.dumps({"K": K.tolist(), "image_size": [640, 480], "dist": [1, 2, 3]}),
     "dist must hold 4, 5, 8, 12 or 14"),
    (json.dumps({"K": K.tolist(), "image_size": [640, 480], "dist": [0, 0, 0, 0, float("inf")]}),
     "finite"),
])
def test_bad_calibration_files_are_named(tmp_path, content, message):
    (tmp_path / "cal.json").write_text(content)
    with pytest.raises(PluginError, match=message) as err:
        _est(tmp_path, calibration="cal.json")
    assert "cal.json" in str(err.value)


def test_a_missing_calibration_file_says_how_to_make_one(tmp_path):
    with pytest.raises(PluginError, match="edge-agent calibrate"):
        _est(tmp_path, calibration="camera.json")


def test_calibration_of_another_aspect_ratio_is_refused(tmp_path):
    _write_cal(tmp_path, K, (640, 480))
    est = _est(tmp_path, calibration="camera.json")
    with pytest.raises(PluginError, match="different aspect ratio"):
        est.estimate(_kps(p=(1, 1, 1.0)), _frame(np.ones((360, 640), np.uint16), size=(640, 360)))


@pytest.mark.parametrize("bad, message", [
    ({"window_px": 4}, "positive odd"), ({"min_valid_fraction": 0.0}, "min_valid_fraction"),
    ({"max_spread_mm": 0.0}, "max_spread_mm"), ({"min_depth_mm": 900.0, "max_depth_mm": 800.0},
                                                 "min_depth_mm < max_depth_mm"),
])
def test_bad_options(bad, message):
    with pytest.raises(PluginError, match=message):
        _est(**bad)


def test_pairs_with_any_detector(host):
    provider = host.get("estimator", "stereo-depth")
    assert provider.requires == frozenset()
    for detector in host.names("detector"):
        check_pair(host, detector, "stereo-depth")


def test_end_to_end_on_the_emulated_oak():
    from edge_agent_plugins import depthai_source as ds
    from hil_mocks.fake_oak import FakeOakPipeline, Scenario, ScenarioDevice, Segment

    sc = Scenario(segments=(Segment(5, end="idle"),), depth=True, width=128, height=96)
    device = ScenarioDevice(sc)
    opts = {k: o.default for k, o in ds.OPTIONS.items()}
    opts.update(width=128, height=96, depth=True)
    src = ds.DepthAISource(opts, PluginContext(config_dir=Path("."), data_dir=Path(".")),
                           lambda: FakeOakPipeline(device))
    src.open()
    est = _est()
    try:
        for expected in sc.frames(0):
            frame = src.read(1.0)
            # the scenario's left eighth has no depth; the rest is a plane
            out = est.estimate(_kps(wrist=(80.0, 40.0, 1.0), thumb_tip=(5.0, 40.0, 1.0)), frame)
            assert set(out.points) == {"wrist"}
            z = 600 + expected.seq % 100
            w = out.points["wrist"]
            assert w.z_mm == z
            assert w.x_mm == pytest.approx((80.0 - sc.K[0, 2]) / sc.K[0, 0] * z)
    finally:
        src.close()
