"""`onnx-hands`: MediaPipe's geometry re-implemented, real photos, letterbox, tracking.

The landmark-by-landmark agreement with recorded MediaPipe output is
tests/test_onnx_agreement.py; this file checks the pieces and the behaviour around them.
"""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent import models
from edge_agent.plugins import PluginHost
from edge_agent.types import Frame, PluginError
from edge_agent_plugins import hand_common, onnx_hands
from edge_agent_plugins import onnx_hands_geometry as geo

HANDS = Path(__file__).parent / "data" / "hands"
POSITIVES = ("hand_side_src.jpg", "hand_open_palm.jpg", "hand_spread.jpg", "hand_dark.jpg")
NEGATIVES = ("neg_fruits.jpg", "neg_building.jpg", "neg_home.jpg")


def photo(name):
    image = cv2.imread(str(HANDS / name))
    assert image is not None, f"missing test photo {name}"
    return image


def options(**kw):
    opts = {k: o.default for k, o in onnx_hands.OPTIONS.items()}
    opts.update(kw)
    return opts


@pytest.fixture(scope="module")
def provisioned():
    reason = onnx_hands.unavailable_reason()
    if reason:
        pytest.skip(f"onnx-hands unavailable: {reason}")


@pytest.fixture(scope="module")
def still(provisioned):
    return onnx_hands.OnnxHands(options(tracking=False, max_hands=2))


def size_px(points):
    return float(np.ptp(points, axis=0).max())


# -- geometry, no models needed ----------------------------------------------------------------


def test_anchors_follow_the_palm_detector_layout():
    anchors = geo.ssd_anchor_centres()
    assert anchors.shape == (2016, 2)
    # stride 8: 24×24 cells, 2 anchors each; then stride 16 (3 layers): 12×12 cells, 6 each
    assert np.allclose(anchors[0], anchors[1]) and np.allclose(anchors[0], [0.5 / 24, 0.5 / 24])
    assert np.allclose(anchors[2], [1.5 / 24, 0.5 / 24])
    assert np.allclose(anchors[1152:1158], [0.5 / 12, 0.5 / 12])
    assert np.allclose(anchors[1158], [1.5 / 12, 0.5 / 12])
    assert np.allclose(anchors[-1], [11.5 / 12, 11.5 / 12])


def test_decode_thresholds_on_the_sigmoid_and_offsets_from_the_anchor():
    anchors = np.array([[0.25, 0.5], [0.75, 0.5]], np.float32)
    reg = np.zeros((2, 18), np.float32)
    reg[1, :4] = [19.2, -9.6, 48.0, 96.0]  # input px
    reg[1, 4:6] = [-19.2, 0.0]
    logits = np.array([0.0, 3.0], np.float32)
    boxes, kps, scores = geo.decode_palms(reg, logits, anchors, min_score=0.6)
    assert scores.shape == (1,) and scores[0] == pytest.approx(1 / (1 + math.exp(-3)))
    assert np.allclose(boxes[0], [0.85, 0.45, 0.25, 0.5])
    assert np.allclose(kps[0, 0], [0.65, 0.5]) and np.allclose(kps[0, 1], [0.75, 0.5])
    reg[1, 2] = -48.0  # no area: dropped, not passed to the NMS
    assert geo.decode_palms(reg, logits, anchors, min_score=0.6)[2].shape == (0,)


def test_weighted_nms_merges_overlaps_by_score_and_keeps_the_rest():
    boxes = np.array([[0.5, 0.5, 0.2, 0.2], [0.52, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]])
    kps = np.stack([np.full((7, 2), 0.5), np.full((7, 2), 0.6), np.full((7, 2), 0.1)])
    scores = np.array([0.9, 0.6, 0.8])
    out = geo.weighted_nms(boxes, kps, scores)
    assert [round(s, 3) for _, _, s in out] == [0.9, 0.8]
    merged, merged_kps, _ = out[0]
    assert merged[0] == pytest.approx((0.5 * 0.9 + 0.52 * 0.6) / 1.5)
    assert merged[2] == pytest.approx(0.2)
    assert np.allclose(merged_kps, (0.5 * 0.9 + 0.6 * 0.6) / 1.5)
    assert np.allclose(out[1][0], boxes[2])
    assert len(geo.weighted_nms(boxes, kps, scores, max_out=1)) == 1


@pytest.mark.parametrize("rotation", [0.0, 0.7, -2.5])
def test_crop_and_projection_are_inverse(rotation):
    roi = geo.Roi(300.0, 200.0, 120.0, 120.0, rotation)
    m = geo.crop_matrix(roi, 224)
    t = np.array([[0.1, 0.2], [0.5, 0.5], [0.9, 0.7]])
    image_pts = geo.tensor_to_image(t, roi)
    back = (m[:, :2] @ image_pts.T).T + m[:, 2]
    assert np.allclose(back / 224, t)
    assert np.allclose(image_pts[1], [300, 200])


@pytest.mark.parametrize("border", [cv2.BORDER_REPLICATE, cv2.BORDER_CONSTANT])
def test_crop_is_the_warp_as_a_batch_of_one(border):
    rng = np.random.default_rng(7)
    image = cv2.resize(photo("hand_side_src.jpg"), (320, 240))
    crop = onnx_hands.Crop(64, border)
    for _ in range(20):  # inside the image, and beyond its borders
        roi = geo.Roi(rng.uniform(0, 320), rng.uniform(0, 240), rng.uniform(40, 300),
                      rng.uniform(40, 300), rng.uniform(-math.pi, math.pi))
        expected = cv2.warpAffine(image, geo.crop_matrix(roi, 64), (64, 64),
                                  flags=cv2.INTER_LINEAR, borderMode=border)
        tensor = crop(image, roi)
        assert tensor.shape == (1, 64, 64, 3) and tensor.dtype == np.uint8
        assert np.array_equal(tensor[0], expected), roi


def test_rect_transformation_shifts_along_the_rotated_axis():
    upright = geo.transform_roi(geo.Roi(100, 100, 40, 20, 0.0), scale=2.0, shift_y=-0.5)
    assert (upright.cx, upright.cy, upright.w, upright.h) == (100, 90, 80, 80)
    quarter = geo.transform_roi(geo.Roi(100, 100, 40, 20, math.pi / 2), scale=1.0, shift_y=-0.5)
    assert quarter.cx == pytest.approx(110) and quarter.cy == pytest.approx(100)


def test_landmark_roi_turns_the_hand_upright():
    # a hand pointing right: wrist at the left, finger bases to its right
    pts = np.zeros((21, 2))
    pts[:, 0] = np.linspace(100, 200, 21)
    pts[:, 1] = 200 + np.tile([-20, 0, 20], 7)
    pts[geo.WRIST] = [100, 200]
    for i in (geo.INDEX_MCP, geo.MIDDLE_MCP, geo.RING_MCP):
        pts[i, 1] = 200
    roi = geo.landmarks_roi(pts)
    assert roi.rotation == pytest.approx(math.pi / 2)
    assert roi.w == pytest.approx(roi.h)
    assert roi.cx > 150  # shifted towards the fingers


# -- registration and options ---------------------------------------------------------------


def test_registered_as_a_detector_with_its_features(monkeypatch, tmp_path):
    monkeypatch.setenv(models.DATA_DIR_ENV, str(tmp_path))
    host = PluginHost(strict=True)
    host.add(onnx_hands, name="onnx-hands")
    provider = host.get("detector", "onnx-hands")
    assert provider.provides == {"landmarks21", "world_landmarks"}
    assert not provider.available
    assert "run edge-agent models provision" in provider.unavailable
    assert set(provider.options) == {"model", "max_hands", "tracking", "min_detection_confidence",
                                     "min_tracking_confidence", "intra_op_threads", "hand"}
    with pytest.raises(PluginError, match="edge-agent models provision"):
        onnx_hands.OnnxHands(options())


def test_models_from_another_converter_version_are_unavailable(monkeypatch, tmp_path):
    for name in models.CATALOG:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / models.MANIFEST).write_text(json.dumps({"converter_version": 0}))
    monkeypatch.setenv(models.DATA_DIR_ENV, str(tmp_path))
    assert "another edge-agent version" in onnx_hands.unavailable_reason()


def test_a_hand_side_needs_both_hands_looked_for():
    with pytest.raises(PluginError, match="hand = 'right' needs max_hands = 2"):
        onnx_hands.OnnxHands(options(hand="right"))


@pytest.mark.parametrize("key, value, message", [
    ("max_hands", 0, "max_hands must be at least 1, not 0"),
    ("min_detection_confidence", 1.5,
     "min_detection_confidence must be at least 0 and at most 1, not 1.5"),
    ("min_tracking_confidence", -0.1,
     "min_tracking_confidence must be at least 0 and at most 1, not -0.1"),
    ("intra_op_threads", 0, "intra_op_threads must be at least 1, not 0"),
])
def test_options_out_of_their_bounds_are_named(key, value, message):
    assert onnx_hands.OPTIONS[key].problem(key, value) == message


@pytest.mark.parametrize("usable_cores, threads", [(1, 1), (2, 2), (8, 2)])
def test_two_threads_by_default_unless_the_process_has_one_core(monkeypatch, usable_cores,
                                                                threads):
    monkeypatch.setattr(onnx_hands.os, "sched_getaffinity", lambda pid: set(range(usable_cores)))
    assert onnx_hands.default_intra_op_threads() == threads


def test_both_sessions_stop_spinning_when_a_run_returns(provisioned):
    """Spinning on, one session's idle workers held the second core through the other's run:
    palm detection on every frame took 21 ms at 2 threads instead of 13 ms at 1."""
    detector = onnx_hands.OnnxHands(options(intra_op_threads=2))
    for session in (detector._palm, detector._landmark):
        so = session.get_session_options()
        assert so.intra_op_num_threads == 2
        assert so.get_session_config_entry("session.force_spinning_stop") == "1"


def test_model_and_hand_are_enumerated_options():
    assert "model must be one of 'lite', 'full'" in onnx_hands.OPTIONS["model"].problem("model", "heavy")
    assert "hand must be one of 'any', 'left', 'right'" in onnx_hands.OPTIONS["hand"].problem("hand", "both")


# -- real photos ------------------------------------------------------------------------------



def test_reported_pixels_turn_with_the_image(still):
    """Pixel centres are where DESIGN §4 puts them: turn the photo by 180° (pixel u goes to
    W - 1 - u) and the ROI with it, and the crop is the same, so the model says the same, and
    the reported points must turn too. With `u_px = X - 0.5` they were 1 px off."""
    image = photo("hand_side_src.jpg")
    height, width = image.shape[:2]
    turned = np.ascontiguousarray(image[::-1, ::-1])
    roi = still.palm_rois(image)[0]
    roi_turned = geo.Roi(width - 1 - roi.cx, height - 1 - roi.cy, roi.w, roi.h,
                         geo.normalize_radians(roi.rotation + math.pi))
    crops = [still._landmark_crop(image, roi).astype(int),
             still._landmark_crop(turned, roi_turned).astype(int)]
    assert np.abs(crops[0] - crops[1]).max() <= 1  # the same crop, but for fixed-point rounding
    points = [hand_common.keypoints(still.landmarks(img, r).landmarks.tolist(), width=width,
                                    height=height, confidence=1.0)
              for img, r in ((image, roi), (turned, roi_turned))]
    off = np.array([[q.u_px - (width - 1 - p.u_px), q.v_px - (height - 1 - p.v_px)]
                    for p, q in zip(points[0].values(), points[1].values())])
    assert np.all(np.abs(off.mean(axis=0)) < 0.05) and np.abs(off).max() < 0.5, off

@pytest.mark.parametrize("name", POSITIVES)
def test_finds_the_hand_in_real_photos(still, name):
    image = photo(name)
    kp = still.detect(Frame(image=image, t_ns=5, seq=7))
    assert (kp.t_ns, kp.seq) == (5, 7)
    assert len(kp.points) == 21
    for clinical in ("thumb_tip", "index_tip", "wrist"):
        assert kp.get(clinical) is not None
    assert kp.get("index_tip") is kp.points["index_finger_tip"]
    inside = [p for p in kp.points.values() if p.confidence > 0]
    assert len(inside) >= 15
    assert all(0.5 <= p.confidence <= 1.0 for p in inside)
    # world landmarks are metric: the palm (wrist → middle finger base) of an adult hand
    wrist, mcp = (np.array(kp.world_mm[n]) for n in ("wrist", "middle_finger_mcp"))
    assert 60.0 < np.linalg.norm(wrist - mcp) < 120.0


@pytest.mark.parametrize("name", NEGATIVES)
def test_no_hand_in_photos_without_one(still, name):
    kp = still.detect(Frame(image=photo(name), t_ns=0, seq=0))
    assert kp.points == {} and kp.world_mm is None


def test_points_beyond_the_border_get_confidence_zero(still):
    # hand_side_src: the wrist is cut by the left border, MediaPipe extrapolates it
    kp = still.detect(Frame(image=photo("hand_side_src.jpg"), t_ns=0, seq=0))
    assert kp.points["wrist"].u_px < 0 and kp.points["wrist"].confidence == 0.0
    assert kp.points["index_finger_tip"].confidence > 0.5


def paste(hand, canvas, offset):
    big = np.full((*canvas, 3), 40, np.uint8)
    x, y = offset
    big[y:y + hand.shape[0], x:x + hand.shape[1]] = hand
    return big


@pytest.mark.parametrize("canvas,offset", [((480, 1000), (700, 10)), ((1000, 480), (10, 700))])
def test_letterbox_is_undone(still, canvas, offset):
    """A hand pasted into a wide or a tall frame is found where it is in a square frame.

    The square frame needs no letterbox and shows the hand at about the same scale, so the
    palm ROI itself must agree, before the landmark model could make up for a misplaced crop.
    The hand sits near the padded side, where a letterbox not undone would put the ROI ~70 px
    (a quarter of it) off; the palm detector alone moves its box by up to ~5% when the hand
    moves across its anchor grid, and its size by up to 15%.
    """
    hand = photo("hand_open_palm.jpg")
    square_offset = (400, 400)
    square = paste(hand, (1000, 1000), square_offset)
    framed = paste(hand, canvas, offset)
    shift = np.subtract(offset, square_offset)
    (roi_square,), (roi) = still.palm_rois(square), still.palm_rois(framed)
    assert len(roi) == 1
    assert roi[0].cx - shift[0] == pytest.approx(roi_square.cx, abs=0.1 * roi_square.w)
    assert roi[0].cy - shift[1] == pytest.approx(roi_square.cy, abs=0.1 * roi_square.w)
    assert roi[0].w == pytest.approx(roi_square.w, rel=0.2)
    expected = still.hands(square)[0].landmarks + shift
    got = still.hands(framed)
    assert len(got) == 1
    error = np.linalg.norm(got[0].landmarks - expected, axis=1)
    assert np.median(error) < 0.02 * size_px(expected)


def test_hand_option_picks_the_subjects_side(provisioned):
    # an unmirrored left hand, palm to the camera (thumb on the image's left)
    image = photo("hand_open_palm.jpg")
    left = onnx_hands.OnnxHands(options(hand="left", tracking=False, max_hands=2))
    right = onnx_hands.OnnxHands(options(hand="right", tracking=False, max_hands=2))
    assert left.detect(Frame(image, 0, 0)).points
    assert right.detect(Frame(image, 0, 0)).points == {}
    # mirrored, it is a right hand
    assert right.detect(Frame(cv2.flip(image, 1), 0, 0)).points


# -- tracking ---------------------------------------------------------------------------------


def moving_clip(n=12):
    """A hand photo sliding across a 640×480 frame, a few px per frame."""
    hand = photo("hand_side_src.jpg")
    frames, shifts = [], []
    for i in range(n):
        dx, dy = 4.0 * i, 2.0 * math.sin(i / 3)
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        frames.append(cv2.warpAffine(hand, m, (640, 480), borderMode=cv2.BORDER_REPLICATE))
        shifts.append((dx, dy))
    return frames, np.array(shifts)


def test_tracking_runs_palm_detection_once_and_follows_the_hand(provisioned, still):
    frames, _ = moving_clip()
    det = onnx_hands.OnnxHands(options(tracking=True))
    for i, image in enumerate(frames):
        tracked = det.hands(image)
        assert len(tracked) == 1, f"frame {i}: lost the hand"
        fresh = still.hands(image)[0].landmarks
        error = np.linalg.norm(tracked[0].landmarks - fresh, axis=1)
        assert np.median(error) < 0.02 * size_px(fresh), f"frame {i}"
    assert det.palm_runs == 1


def test_a_lost_hand_brings_palm_detection_back(provisioned):
    frames, _ = moving_clip(3)
    det = onnx_hands.OnnxHands(options(tracking=True))
    assert det.hands(frames[0]) and det.palm_runs == 1
    assert det.hands(np.zeros_like(frames[0])) == []  # tracked ROI empty: presence drops
    assert det.palm_runs == 1
    assert det.hands(frames[1]) and det.palm_runs == 2  # lost → palm detection again
    assert det.hands(frames[2]) and det.palm_runs == 2


def test_association_drops_an_roi_overlapping_a_later_one():
    a = geo.Roi(100.0, 100.0, 80.0, 80.0, 0.0)
    same_hand = geo.Roi(106.0, 104.0, 80.0, 80.0, 0.3)
    other = geo.Roi(300.0, 100.0, 80.0, 80.0, 0.0)
    assert onnx_hands.associate([a, other, same_hand]) == [other, same_hand]
    assert onnx_hands.associate([a, other]) == [a, other]


def test_two_tracked_rois_on_one_hand_give_the_other_hand_back(provisioned):
    hand = cv2.resize(photo("hand_open_palm.jpg"), (260, 260))
    canvas = np.zeros((480, 800, 3), np.uint8)
    canvas[110:370, 70:330], canvas[110:370, 470:730] = hand, hand[:, ::-1]
    det = onnx_hands.OnnxHands(options(tracking=True, max_hands=2))
    sides = [h.side for h in det.hands(canvas)]
    assert sorted(sides) == ["left", "right"]
    # both trackers end up on the left hand, as after one hand passed over the other
    r = det._tracked[sides.index("left")]
    det._tracked = [r, geo.Roi(r.cx + 6, r.cy + 4, r.w, r.h, r.rotation)]
    runs = det.palm_runs
    assert sorted(h.side for h in det.hands(canvas)) == ["left", "right"]
    assert det.palm_runs == runs + 1


def test_without_tracking_every_frame_is_detected(provisioned):
    frames, _ = moving_clip(3)
    det = onnx_hands.OnnxHands(options(tracking=False))
    for image in frames:
        assert det.hands(image)
    assert det.palm_runs == 3


def test_bad_images_are_refused(still):
    with pytest.raises(PluginError, match="uint8 BGR"):
        still.detect(Frame(np.zeros((10, 10), np.uint8), 0, 0))
