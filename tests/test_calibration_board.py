"""Board calibration on rendered views with known intrinsics and distortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import board_render as br
from edge_agent.calibration import board as B

CHESS = B.BoardSpec(9, 6, 25.0)
CHARUCO = B.BoardSpec(7, 5, 30.0, charuco=True, marker_mm=22.0, dictionary="4X4_50")


def _gray(img):
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


@pytest.fixture(scope="module")
def chess_views():
    renderer = br.Renderer(CHESS)
    rng = np.random.default_rng(0)
    det = B.Detector(CHESS)
    views = []
    for i, pose in enumerate(renderer.poses(15, rng)):
        d, why = det.detect(_gray(renderer.render(*pose, rng=rng)))
        assert d is not None, why
        views.append(B.View(f"view{i}", d))
    return renderer, views


def _assert_intrinsics(K):
    assert K[0, 0] == pytest.approx(br.K_TRUE[0, 0], rel=0.003)
    assert K[1, 1] == pytest.approx(br.K_TRUE[1, 1], rel=0.003)
    assert np.hypot(K[0, 2] - br.K_TRUE[0, 2], K[1, 2] - br.K_TRUE[1, 2]) < 2.0


def test_chessboard_recovers_intrinsics(chess_views):
    _, views = chess_views
    cal = B.calibrate_views(views, br.SIZE)
    _assert_intrinsics(cal.K)
    assert cal.dist[0] == pytest.approx(br.DIST_TRUE[0], abs=0.03)
    assert cal.rms_px < 0.3 and len(cal.views) == 15 and not cal.rejected
    doc = cal.to_json(CHESS)
    assert doc["image_size"] == [640, 480] and len(doc["dist"]) == 5
    assert len(doc["per_view_rms_px"]) == 15 and 0.3 < doc["coverage"] <= 1.0
    assert doc["pose_diversity_deg"] > 15 and doc["warnings"] == []


def test_charuco_recovers_intrinsics():
    renderer = br.Renderer(CHARUCO)
    rng = np.random.default_rng(1)
    det = B.Detector(CHARUCO)
    views = []
    for i, pose in enumerate(renderer.poses(12, rng)):
        d, why = det.detect(_gray(renderer.render(*pose, rng=rng)))
        assert d is not None, why
        views.append(B.View(f"v{i}", d))
    cal = B.calibrate_views(views, br.SIZE)
    _assert_intrinsics(cal.K)


def test_per_view_rms_outlier_is_rejected_with_the_reason(chess_views):
    _, views = chess_views
    bad = [B.View(v.name, B.Detection(v.detection.image_points.copy(), v.detection.object_points))
           for v in views]
    pts = bad[4].detection.image_points
    pts[::2] += np.float32([3.0, -3.0])  # half its corners off by 4 px
    cal = B.calibrate_views(bad, br.SIZE)
    assert [r["image"] for r in cal.rejected] == ["view4"]
    assert "per-view RMS" in cal.rejected[0]["reason"] and "outlier" in cal.rejected[0]["reason"]
    _assert_intrinsics(cal.K)


def test_blurred_view_is_rejected(chess_views):
    renderer, _ = chess_views
    rng = np.random.default_rng(5)
    pose = renderer.poses(1, rng)[0]
    det = B.Detector(CHESS)
    sharp, _ = det.detect(_gray(renderer.render(*pose)))
    blurred, _ = det.detect(_gray(renderer.render(*pose, blur_sigma=3.5)))
    assert B.blur_reason(sharp, 5.0) is None
    assert blurred is not None and B.blur_reason(blurred, 5.0).startswith("blur: edge width")


def test_few_and_similar_views_are_warned_about(chess_views):
    renderer, views = chess_views
    cal = B.calibrate_views(views[:5], br.SIZE)
    assert any("only 5 views" in w for w in cal.warnings)
    # the same board orientation moved around: no tilt diversity
    rvec = np.array([0.3, 0.1, 0.0])
    det = B.Detector(CHESS)
    same = []
    R = cv2.Rodrigues(rvec)[0]
    for i, uv in enumerate(([250, 200], [400, 220], [300, 300], [380, 260])):
        centre = np.linalg.solve(br.K_TRUE, [*uv, 1.0]) * 480
        t = centre - R @ np.append(renderer.board_size_mm() / 2, 0.0)
        d, why = det.detect(_gray(renderer.render(rvec, t)))
        assert d is not None, why
        same.append(B.View(str(i), d))
    cal = B.calibrate_views(same, br.SIZE)
    assert any("views too similar" in w for w in cal.warnings)
    assert cal.diversity_deg < 1.0


def test_coverage_is_the_image_fraction_under_the_boards():
    pts = np.array([[0, 0], [320, 0], [320, 480], [0, 480]], np.float32)
    view = B.View("left half", B.Detection(pts, np.zeros((4, 3), np.float32)))
    assert B.coverage([view], (640, 480)) == pytest.approx(0.5, abs=0.02)


def test_table_pose_puts_the_board_at_z_zero_below_the_camera(chess_views):
    renderer, _ = chess_views
    rvec, tvec = np.array([2.6, 0.1, 0.05]), np.array([-100.0, -60.0, 600.0])
    det, why = B.Detector(CHESS).detect(_gray(renderer.render(rvec, tvec)))
    assert det is not None, why
    T = B.table_pose(det, br.K_TRUE, br.DIST_TRUE)
    R = cv2.Rodrigues(rvec)[0]
    corners_cam = CHESS.object_points() @ R.T + tvec
    in_table = corners_cam @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(in_table[:, 2], 0, atol=0.5)
    normal_cam = R[:, 2]
    height = abs(normal_cam @ tvec)
    assert T[2, 3] == pytest.approx(height, rel=1e-3)  # camera height above the table, z up


@pytest.mark.parametrize("text", ["9by6", "9x", "1x6", ""])
def test_bad_pattern_strings(text):
    with pytest.raises(B.BoardError, match="expected CxR"):
        B.parse_pattern(text)


def test_bad_charuco_description():
    with pytest.raises(B.BoardError, match="unknown ArUco dictionary"):
        B.BoardSpec(5, 5, 30.0, charuco=True, marker_mm=20.0, dictionary="DICT_9X9_1")
    with pytest.raises(B.BoardError, match="--marker-mm"):
        B.BoardSpec(5, 5, 30.0, charuco=True, marker_mm=None)
    with pytest.raises(B.BoardError, match="--marker-mm"):
        B.BoardSpec(5, 5, 30.0, charuco=True, marker_mm=float("nan"))


@pytest.mark.parametrize("square_mm", [0.0, -25.0, float("inf"), float("nan")])
def test_a_square_size_that_is_no_length_is_named(square_mm):
    """inf reached calibrateCamera and came back as an OpenCV assertion."""
    with pytest.raises(B.BoardError, match="--square-mm must be a positive number"):
        B.BoardSpec(9, 6, square_mm)


def _far_view(renderer, z_mm, *, blur_sigma=0.0, contrast=1.0):
    """A board ~`z_mm` away, slightly tilted: at 2000 mm its squares are about 10 px."""
    R = cv2.Rodrigues(np.array([0.3, 0.2, 0.0]))[0]
    t = np.array([0.0, 0.0, z_mm]) - R @ np.append(renderer.board_size_mm() / 2, 0.0)
    gray = _gray(renderer.render(cv2.Rodrigues(R)[0].ravel(), t, blur_sigma=blur_sigma,
                                 rng=np.random.default_rng(1))).astype(np.float32)
    return np.clip(128 + contrast * (gray - 128), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("live", [False, True])
def test_small_faint_and_steep_boards_are_found(chess_views, live):
    renderer, _ = chess_views
    det = B.Detector(CHESS)
    for view in (_far_view(renderer, 2000), _far_view(renderer, 2400),
                 _far_view(renderer, 600, contrast=0.3)):
        found, why = det.detect(view, live=live)
        assert found is not None, why
        assert B.blur_reason(found, 5.0) is None, found.edge_width_px
    if not live:  # image files get the exhaustive search itself: nothing to compare with
        return
    rng = np.random.default_rng(3)
    for pose in renderer.poses(15, rng, max_tilt_deg=70):
        view = _gray(renderer.render(*pose, rng=rng))
        sb, _ = cv2.findChessboardCornersSB(
            view, (CHESS.cols, CHESS.rows), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        assert (det.detect(view, live=live)[0] is not None) == sb


def test_small_squares_get_an_edge_width_so_blur_is_still_seen(chess_views):
    renderer, _ = chess_views
    det = B.Detector(CHESS)
    sharp, _ = det.detect(_far_view(renderer, 2000))
    blurred, _ = det.detect(_far_view(renderer, 2000, blur_sigma=3.5))
    assert 1.0 < sharp.edge_width_px < 2.5
    assert B.blur_reason(blurred, 5.0).startswith("blur: edge width")


def test_live_frames_without_a_board_skip_the_exhaustive_search(chess_views, monkeypatch):
    renderer, _ = chess_views
    calls = []
    search = cv2.findChessboardCornersSB

    def spy(gray, size, flags=0):
        calls.append(flags)
        return search(gray, size, flags=flags)

    monkeypatch.setattr(cv2, "findChessboardCornersSB", spy)
    monkeypatch.setattr(cv2, "findChessboardCorners", lambda *a, **k: pytest.fail("fallback ran"))
    rng = np.random.default_rng(0)
    clutter = np.full((480, 640), 128, np.uint8)
    for _ in range(30):  # an office: screens, papers, shelves
        x, y, w, h = (int(v) for v in rng.integers(0, 400, 4))
        cv2.rectangle(clutter, (x, y % 480), (x + w // 2, (y + h) % 480),
                      int(rng.integers(256)), -1)
    det = B.Detector(CHESS)
    assert det.detect(clutter, live=True) == (None, "board not found")
    assert calls == [0]  # the default search only: no exhaustive one
    calls.clear()
    found, _ = det.detect(_gray(renderer.render(*renderer.poses(1, rng)[0])), live=True)
    assert found is not None and calls[-1] & cv2.CALIB_CB_EXHAUSTIVE
