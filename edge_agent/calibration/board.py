"""Camera intrinsics from a chessboard or ChArUco board, and the table plane (DESIGN §8).

A view is kept only if it helps: views whose board is blurred (OpenCV's edge-width measure) or
whose reprojection RMS is an outlier among the views are rejected with the reason, and the
calibration is redone without them. The result says how much of the image the boards covered
(lens distortion is only constrained where corners were seen) and warns when there are too few
views or the board was hardly tilted between them (the focal length is then poorly determined).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

MIN_VIEWS = 3  # calibrateCamera needs a few; fewer is an error, not a warning
FEW_VIEWS = 10
MIN_DIVERSITY_DEG = 15.0
MIN_CORNERS = 6
COVERAGE_GRID = 8  # coverage mask resolution: 1/8 of the image
_UNMEASURED = 9999.0  # estimateChessboardSharpness's answer when it cannot measure


class BoardError(ValueError):
    """Bad board description or unusable images; the message is shown as is."""


_PAIR = re.compile(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*")


def parse_pair(text: str) -> tuple[int, int] | None:
    """(a, b) from "AxB" (x, X or ×, spaces allowed), or None; also --image-size's parser."""
    m = _PAIR.fullmatch(text or "")
    return (int(m.group(1)), int(m.group(2))) if m else None


def parse_pattern(text: str) -> tuple[int, int]:
    pair = parse_pair(text)
    if pair is None or min(pair) < 2:
        raise BoardError(f"--pattern {text!r}: expected CxR with C, R >= 2, e.g. 9x6")
    return pair


def aruco_dictionary(name: str) -> Any:
    key = name.strip().upper()
    key = key if key.startswith("DICT_") else "DICT_" + key
    if not hasattr(cv2.aruco, key):
        known = sorted(n[5:] for n in dir(cv2.aruco) if n.startswith("DICT_") and n.isupper())
        raise BoardError(f"--dict {name!r}: unknown ArUco dictionary (known: {', '.join(known)})")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


@dataclass(frozen=True)
class BoardSpec:
    """A chessboard (cols × rows inner corners) or a ChArUco board (cols × rows squares)."""

    cols: int
    rows: int
    square_mm: float
    charuco: bool = False
    marker_mm: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise BoardError(f"--square-mm must be a positive number, not {self.square_mm}")
        if self.charuco:
            if self.cols < 3 or self.rows < 3:
                raise BoardError("a ChArUco board needs at least 3x3 squares (--pattern counts "
                                 "squares for ChArUco)")
            if self.marker_mm is None or not 0 < self.marker_mm < self.square_mm:
                raise BoardError("--marker-mm must be given for ChArUco and be smaller than "
                                 "--square-mm")
            aruco_dictionary(self.dictionary)

    @property
    def label(self) -> str:
        kind = "ChArUco" if self.charuco else "chessboard"
        unit = "squares" if self.charuco else "inner corners"
        return f"{kind} {self.cols}x{self.rows} {unit}, {self.square_mm:g} mm"

    def object_points(self) -> np.ndarray:
        """Chessboard inner corners in the board frame (mm, z = 0), OpenCV's order."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        return np.column_stack([grid * self.square_mm, np.zeros(len(grid))]).astype(np.float32)

    def charuco_board(self) -> Any:
        return cv2.aruco.CharucoBoard((self.cols, self.rows), float(self.square_mm),
                                      float(self.marker_mm), aruco_dictionary(self.dictionary))


@dataclass
class Detection:
    image_points: np.ndarray  # (N, 2) float32, px
    object_points: np.ndarray  # (N, 3) float32, mm
    edge_width_px: float | None = None  # chessboards: OpenCV's sharpness (edge width)


class Detector:
    """Finds the board in grey images; keeps the OpenCV objects between calls."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        if spec.charuco:
            self.board = spec.charuco_board()
            self.charuco = cv2.aruco.CharucoDetector(self.board)

    def detect(self, gray: np.ndarray, *, live: bool = False) -> tuple[Detection | None, str]:
        """The detection, or None with the reason.

        Most ``live`` frames (a camera stream) show no board, and the exhaustive search costs
        100-250 ms on them at 640x480. The same search without the exhaustive flag turns them
        away in 15-25 ms and finds every board the exhaustive one does in the tests (small,
        steep, low-contrast boards included, which OpenCV's quicker checkChessboard misses);
        the exhaustive search then runs only where it saw one. Image files always get it.
        """
        if self.spec.charuco:
            return self._detect_charuco(gray)
        size = (self.spec.cols, self.spec.rows)
        if live and not cv2.findChessboardCornersSB(gray, size)[0]:
            return None, "board not found"
        ok, corners = cv2.findChessboardCornersSB(
            gray, size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCorners(
                gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None, "board not found"
            corners = cv2.cornerSubPix(
                gray, corners, (5, 5), (-1, -1),
                (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3))
        return Detection(corners.reshape(-1, 2).astype(np.float32), self.spec.object_points(),
                         _edge_width_px(gray, size, corners)), ""

    def _detect_charuco(self, gray: np.ndarray) -> tuple[Detection | None, str]:
        corners, ids, _, _ = self.charuco.detectBoard(gray)
        if corners is None or ids is None or len(ids) < MIN_CORNERS:
            n = 0 if ids is None else len(ids)
            return None, f"board not found ({n} ChArUco corners, need {MIN_CORNERS})"
        obj, img = self.board.matchImagePoints(corners, ids)
        obj = obj.reshape(-1, 3).astype(np.float32)
        if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(axis=0), tol=1e-6) < 2:
            return None, "ChArUco corners all on one line"
        return Detection(img.reshape(-1, 2).astype(np.float32), obj), ""


def _edge_width_px(gray: np.ndarray, size: tuple[int, int], corners: np.ndarray) -> float | None:
    """OpenCV's edge width, or None where it cannot be measured. OpenCV gives up (returns
    9999) on squares below about 10 px; there it measures the image at twice the size, which
    on rendered boards reads the same widths within 0.5 px where both work (11-20 px squares)."""
    width = cv2.estimateChessboardSharpness(gray, size, corners)[0][0]
    if width < _UNMEASURED:
        return float(width)
    big = cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    width = cv2.estimateChessboardSharpness(big, size, (corners + 0.5) * 2 - 0.5)[0][0]
    return float(width) / 2 if width < _UNMEASURED else None


@dataclass
class View:
    name: str
    detection: Detection
    rms_px: float = math.nan


@dataclass
class BoardCalibration:
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray  # k1, k2, p1, p2, k3
    rms_px: float
    views: list[View]
    rejected: list[dict[str, str]]
    coverage: float
    diversity_deg: float
    warnings: list[str] = field(default_factory=list)

    def to_json(self, spec: BoardSpec) -> dict[str, Any]:
        """The camera calibration JSON of DESIGN §8 plus what review needs."""
        return {
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": [float(v) for v in self.dist],
            "rms_px": self.rms_px,
            "per_view_rms_px": [v.rms_px for v in self.views],
            "views": [v.name for v in self.views],
            "rejected": self.rejected,
            "coverage": self.coverage,
            "pose_diversity_deg": self.diversity_deg,
            "warnings": self.warnings,
            "board": {"type": "charuco" if spec.charuco else "chessboard", "cols": spec.cols,
                      "rows": spec.rows, "square_mm": spec.square_mm,
                      **({"marker_mm": spec.marker_mm, "dictionary": spec.dictionary}
                         if spec.charuco else {})},
        }


def blur_reason(det: Detection, max_edge_px: float) -> str | None:
    if det.edge_width_px is not None and det.edge_width_px > max_edge_px:
        return f"blur: edge width {det.edge_width_px:.1f} px > {max_edge_px:g} px"
    return None


def calibrate_views(views: list[View], image_size: tuple[int, int], *,
                    rms_outlier_factor: float = 3.0, rms_floor_px: float = 0.5,
                    rejected: list[dict[str, str]] | None = None) -> BoardCalibration:
    """calibrateCamera, then drop per-view RMS outliers (above `rms_outlier_factor` × the
    median and above `rms_floor_px`) one at a time, worst first, recalibrating each time."""
    rejected = list(rejected or [])
    views = list(views)
    if len(views) < MIN_VIEWS:
        raise BoardError(f"only {len(views)} usable view(s); need at least {MIN_VIEWS} "
                         f"(rejected: {_summary(rejected)})")
    while True:
        K, dist, rms, rvecs = _calibrate(views, image_size)
        worst = int(np.argmax([v.rms_px for v in views]))
        median = float(np.median([v.rms_px for v in views]))
        limit = max(rms_outlier_factor * median, rms_floor_px)
        if views[worst].rms_px <= limit or len(views) <= MIN_VIEWS:
            break
        v = views.pop(worst)
        rejected.append({"image": v.name, "reason": f"per-view RMS {v.rms_px:.2f} px is an "
                         f"outlier (median {median:.2f} px, limit {limit:.2f} px)"})
    normals = [cv2.Rodrigues(r)[0][:, 2] for r in rvecs]
    diversity = max((math.degrees(math.acos(min(1.0, abs(float(a @ b)))))
                     for i, a in enumerate(normals) for b in normals[i + 1:]), default=0.0)
    cal = BoardCalibration(
        image_size=image_size, K=K, dist=dist, rms_px=rms, views=views, rejected=rejected,
        coverage=coverage(views, image_size), diversity_deg=diversity)
    if len(views) < FEW_VIEWS:
        cal.warnings.append(f"only {len(views)} views; use at least {FEW_VIEWS}")
    if diversity < MIN_DIVERSITY_DEG:
        cal.warnings.append(f"views too similar: board orientations differ by at most "
                            f"{diversity:.1f}° (tilt the board more, at least "
                            f"{MIN_DIVERSITY_DEG:g}° between views)")
    if cal.coverage < 0.5:
        cal.warnings.append(f"the boards covered only {100 * cal.coverage:.0f}% of the image; "
                            "move the board towards the edges and corners")
    return cal


def _calibrate(views: list[View], image_size: tuple[int, int]):
    obj = [v.detection.object_points for v in views]
    img = [v.detection.image_points for v in views]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, image_size, None, None,
                                                         criteria=crit)
    except cv2.error as exc:
        raise BoardError(f"calibrateCamera failed on {len(views)} views: "
                         f"{str(exc).strip().splitlines()[-1]}") from None
    for v, r, t in zip(views, rvecs, tvecs):
        proj, _ = cv2.projectPoints(v.detection.object_points, r, t, K, dist)
        err = proj.reshape(-1, 2) - v.detection.image_points
        v.rms_px = float(np.sqrt(np.mean(np.sum(err * err, axis=1))))
    return K, np.asarray(dist, dtype=float).ravel()[:5], float(rms), list(rvecs)


def coverage(views: list[View], image_size: tuple[int, int]) -> float:
    """Fraction of the image inside the convex hull of at least one view's corners."""
    w, h = image_size
    mask = np.zeros((max(1, h // COVERAGE_GRID), max(1, w // COVERAGE_GRID)), np.uint8)
    for v in views:
        hull = cv2.convexHull((v.detection.image_points / COVERAGE_GRID).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def table_pose(det: Detection, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """T_table_cam (x_table = R x_cam + t) from a board lying on the table.

    The table frame is the board's: origin at OpenCV's board origin (a chessboard's first inner
    corner, a ChArUco board's outer corner), x along the first row of corners, z up out of the
    table (towards the camera), y = z × x.
    """
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.image_points, K, dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise BoardError("table image: the board pose could not be solved")
    R_cam_board = cv2.Rodrigues(rvec)[0]
    # board frame: z points into the table, away from the camera; turn it over about x
    flip = np.diag([1.0, -1.0, -1.0])
    R_cam_table = R_cam_board @ flip
    T = np.eye(4)
    T[:3, :3] = R_cam_table.T
    T[:3, 3] = -R_cam_table.T @ tvec.ravel()
    if T[2, 3] <= 0:
        raise BoardError("table image: the camera comes out below the table; the board "
                         "detection is inconsistent")
    return T


def _summary(rejected: list[dict[str, str]]) -> str:
    if not rejected:
        return "none"
    reasons: dict[str, int] = {}
    for r in rejected:
        key = r["reason"].split(":")[0].split(" (")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return ", ".join(f"{n}× {k}" for k, n in reasons.items())
