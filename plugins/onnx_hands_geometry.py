"""MediaPipe Hands' pre- and post-processing, re-implemented in numpy for `onnx-hands`.

Each function stands for one MediaPipe calculator, with that calculator's options from the
hand-tracking graphs (palm_detection_cpu, palm_detection_detection_to_roi,
hand_landmark_cpu, hand_landmark_landmarks_to_roi), so the ONNX detector sees the same crops
and makes the same decisions as MediaPipe and its landmarks agree with MediaPipe's.

Coordinates: MediaPipe's own image coordinates, `X = x_normalised * width`, are used
throughout. Its crops are built from them with OpenCV, so they are OpenCV's pixel coordinates,
centres at integers, which is the core's convention too (DESIGN §4): the plugin reports
`u_px = X`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# palm_detection_cpu.pbtxt: SsdAnchorsCalculator and TensorsToDetectionsCalculator options
PALM_INPUT_PX = 192
PALM_STRIDES = (8, 16, 16, 16)
PALM_ANCHORS_PER_LAYER = 2  # aspect ratio 1.0 plus the interpolated scale (fixed-size anchors)
PALM_SCORE_CLIP = 100.0
PALM_NMS_IOU = 0.3
PALM_KEYPOINTS = 7
WRIST_KEYPOINT, MIDDLE_MCP_KEYPOINT = 0, 2
# palm_detection_detection_to_roi.pbtxt: RectTransformationCalculator
PALM_ROI_SCALE, PALM_ROI_SHIFT_Y = 2.6, -0.5
# hand_landmark_cpu.pbtxt and hand_landmark_landmarks_to_roi.pbtxt
LANDMARK_INPUT_PX = 224
LANDMARK_ROI_SCALE, LANDMARK_ROI_SHIFT_Y = 2.0, -0.1
#: HandLandmarksToRectCalculator looks only at the palm and the fingers' bases.
ROI_LANDMARKS = (0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18)
WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP = 0, 5, 9, 13
_ROI_LANDMARKS = np.array(ROI_LANDMARKS)
_AXIS_LANDMARKS = np.array((WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP))


@dataclass(frozen=True)
class Roi:
    """A rotated rectangle in MediaPipe image coordinates (px); rotation in radians."""

    cx: float
    cy: float
    w: float
    h: float
    rotation: float = 0.0


@dataclass
class Palm:
    """One palm detection: box centre/size and the 7 keypoints, in image px."""

    score: float
    box: np.ndarray  # [cx, cy, w, h]
    keypoints: np.ndarray  # (7, 2)


def normalize_radians(angle: float) -> float:
    return angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))


def ssd_anchor_centres(input_px: int = PALM_INPUT_PX, strides=PALM_STRIDES,
                       per_layer: int = PALM_ANCHORS_PER_LAYER, offset: float = 0.5) -> np.ndarray:
    """(N, 2) anchor centres, normalised, in the SsdAnchorsCalculator's order.

    Consecutive layers with the same stride share one feature map, and each cell of it holds
    the anchors of all those layers; with `fixed_anchor_size` only the centres matter.
    """
    centres = []
    layer = 0
    while layer < len(strides):
        last = layer
        while last < len(strides) and strides[last] == strides[layer]:
            last += 1
        per_cell = per_layer * (last - layer)
        cells = math.ceil(input_px / strides[layer])
        ys, xs = np.meshgrid((np.arange(cells) + offset) / cells,
                             (np.arange(cells) + offset) / cells, indexing="ij")
        grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
        centres.append(np.repeat(grid, per_cell, axis=0))
        layer = last
    return np.concatenate(centres).astype(np.float32)


def decode_palms(regressors: np.ndarray, logits: np.ndarray, anchors: np.ndarray,
                 min_score: float, input_px: int = PALM_INPUT_PX):
    """Boxes, keypoints and scores of the anchors scoring at least `min_score`.

    Tensor-normalised coordinates ([0, 1] across the letterboxed input). The regressors are
    (x, y, w, h, 7 × (x, y)) offsets in input pixels relative to the anchor centre. A box
    without area is dropped, as TensorsToDetections does: it would overlap nothing, not even
    itself, and the weighted NMS could merge it into nothing.
    """
    scores = 1.0 / (1.0 + np.exp(-np.clip(logits.reshape(-1), -PALM_SCORE_CLIP, PALM_SCORE_CLIP)))
    regressors = regressors.reshape(-1, 4 + 2 * PALM_KEYPOINTS)
    keep = np.nonzero((scores >= min_score) & (regressors[:, 2] > 0)
                      & (regressors[:, 3] > 0))[0]
    raw = regressors[keep] / input_px
    centre = anchors[keep]
    boxes = np.concatenate([raw[:, 0:2] + centre, raw[:, 2:4]], axis=1)
    keypoints = raw[:, 4:].reshape(-1, PALM_KEYPOINTS, 2) + centre[:, None, :]
    return boxes, keypoints, scores[keep]


def _iou_xywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of box `a` against boxes `b`, all [cx, cy, w, h]."""
    ax0, ay0, ax1, ay1 = a[0] - a[2] / 2, a[1] - a[3] / 2, a[0] + a[2] / 2, a[1] + a[3] / 2
    bx0, by0 = b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2
    bx1, by1 = b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2
    iw = np.clip(np.minimum(ax1, bx1) - np.maximum(ax0, bx0), 0, None)
    ih = np.clip(np.minimum(ay1, by1) - np.maximum(ay0, by0), 0, None)
    inter = iw * ih
    union = a[2] * a[3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray,
                 iou_threshold: float = PALM_NMS_IOU, max_out: int | None = None):
    """MediaPipe's WEIGHTED non-max suppression.

    The best remaining detection absorbs every detection overlapping it by more than the
    threshold (itself included); the merged box corners and keypoints are their
    score-weighted means, the score is the best one's.
    """
    order = np.argsort(-scores, kind="stable")
    out = []
    while order.size:
        best = order[0]
        overlap = _iou_xywh(boxes[best], boxes[order]) > iou_threshold
        group, order = order[overlap], order[~overlap]
        w = scores[group][:, None]
        corners = np.concatenate([boxes[group, :2] - boxes[group, 2:] / 2,
                                  boxes[group, :2] + boxes[group, 2:] / 2], axis=1)
        c = (corners * w).sum(0) / w.sum()
        merged = np.array([(c[0] + c[2]) / 2, (c[1] + c[3]) / 2, c[2] - c[0], c[3] - c[1]])
        kps = (keypoints[group] * w[:, :, None]).sum(0) / w.sum()
        out.append((merged, kps, float(scores[best])))
        if max_out is not None and len(out) >= max_out:
            break
    return out


def letterbox_roi(width: int, height: int) -> Roi:
    """The whole image padded to a square (ImageToTensor with keep_aspect_ratio)."""
    side = float(max(width, height))
    return Roi(width / 2.0, height / 2.0, side, side, 0.0)


def tensor_to_image(points: np.ndarray, roi: Roi) -> np.ndarray:
    """Tensor-normalised points in a crop of `roi` → image px (LandmarkProjectionCalculator).

    One affine product: this runs on every frame, where a chain of small numpy steps costs
    more than the arithmetic.
    """
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    w, h = roi.w, roi.h
    linear = np.array(((c * w, s * w), (-s * h, c * h)))
    offset = np.array((roi.cx - 0.5 * (c * w - s * h), roi.cy - 0.5 * (s * w + c * h)))
    return points @ linear + offset


def crop_matrix(roi: Roi, out_px: int) -> np.ndarray:
    """2×3 affine taking image px to the `out_px`-square crop of `roi` (for cv2.warpAffine)."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    sx, sy = out_px / roi.w, out_px / roi.h
    a00, a01, a10, a11 = c * sx, s * sx, -s * sy, c * sy
    half = out_px / 2.0
    return np.array(((a00, a01, half - a00 * roi.cx - a01 * roi.cy),
                     (a10, a11, half - a10 * roi.cx - a11 * roi.cy)))


def transform_roi(roi: Roi, *, scale: float, shift_y: float, shift_x: float = 0.0,
                  square_long: bool = True) -> Roi:
    """RectTransformationCalculator, in px: shift along the rotated axes, square, scale."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    dx = roi.w * shift_x * c - roi.h * shift_y * s
    dy = roi.w * shift_x * s + roi.h * shift_y * c
    w, h = roi.w, roi.h
    if square_long:
        w = h = max(w, h)
    return Roi(roi.cx + dx, roi.cy + dy, w * scale, h * scale, normalize_radians(roi.rotation))


def _rotation(start, end) -> float:
    """Angle that turns the start→end vector upright (target 90°, y down)."""
    return normalize_radians(math.pi / 2 - math.atan2(-(end[1] - start[1]), end[0] - start[0]))


def palm_roi(palm: Palm) -> Roi:
    """Palm detection → hand ROI (DetectionsToRects with rotation, then 2.6×, shifted up)."""
    rotation = _rotation(palm.keypoints[WRIST_KEYPOINT], palm.keypoints[MIDDLE_MCP_KEYPOINT])
    raw = Roi(float(palm.box[0]), float(palm.box[1]), float(palm.box[2]), float(palm.box[3]),
              rotation)
    return transform_roi(raw, scale=PALM_ROI_SCALE, shift_y=PALM_ROI_SHIFT_Y)


def landmarks_roi(landmarks_px: np.ndarray) -> Roi:
    """21 landmarks (px) → next frame's ROI (HandLandmarksToRect, then 2×, shifted up).

    The box is the palm points' extent along the hand's own axes; its centre is found in those
    axes and turned back (MediaPipe subtracts the axis-aligned centre first, which a rotation
    about the origin makes unnecessary).
    """
    wrist, index, middle, ring = landmarks_px[_AXIS_LANDMARKS].tolist()
    rotation = _rotation(wrist, ((index[0] + ring[0]) / 4 + middle[0] / 2,
                                 (index[1] + ring[1]) / 4 + middle[1] / 2))
    c, s = math.cos(rotation), math.sin(rotation)
    local = landmarks_px[_ROI_LANDMARKS] @ np.array(((c, -s), (s, c)))
    (x0, y0), (x1, y1) = local.min(0).tolist(), local.max(0).tolist()
    mx, my = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    raw = Roi(mx * c - my * s, mx * s + my * c, x1 - x0, y1 - y0, rotation)
    return transform_roi(raw, scale=LANDMARK_ROI_SCALE, shift_y=LANDMARK_ROI_SHIFT_Y)


def rotate_world(world_m: np.ndarray, rotation: float) -> np.ndarray:
    """World landmarks of a rotated crop → upright (WorldLandmarkProjectionCalculator)."""
    c, s = math.cos(rotation), math.sin(rotation)
    return world_m @ np.array(((c, s, 0.0), (-s, c, 0.0), (0.0, 0.0, 1.0)))


def roi_iou(a: Roi, b: Roi) -> float:
    """Axis-aligned IoU ignoring rotation, as MediaPipe's AssociationNormRectCalculator does."""
    return float(_iou_xywh(np.array([a.cx, a.cy, a.w, a.h]),
                           np.array([[b.cx, b.cy, b.w, b.h]]))[0])
