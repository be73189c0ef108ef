"""Detector "color-markers": the study's foam balls (DESIGN §9), sub-pixel centre and radius.

Two stages, because the balls are small and the frame is large. First, HSV thresholds on a
downscaled frame find candidate blobs cheaply. Then each candidate is measured at full
resolution in a small window by *soft-coverage moments*: pixels well inside the thresholded
blob count 1, pixels well outside count 0, and each pixel of the ring in between counts the
fraction of it that the ball covers, read from a colour feature that is linear in BGR (so a
pixel half covered by the ball has a feature value half-way between the ball's and the
background's, both estimated locally, which copes with shading and with the glove or the
table behind the ball). The sum of the coverages is the outline's area and their centroid is
its centre, so the apparent radius (the equivalent radius sqrt(a·b) of the outline ellipse)
and the centre come out to a few hundredths of a pixel without fitting an edge model. Area
and centroid are conserved by blur, so optical and motion blur do not bias them as long as
the ring holds the blurred edge.

Naming: yellow = thumb_tip, red = index_tip, blue = wrist; of the two green balls `dorsum_1`
is the one nearer to the wrist ball in the image. Without the wrist ball the greens keep the
names they had in the previous frames (nearest assignment); with neither, they are left out
rather than guessed. A ball that is not found, is cut by the image border or looks nothing
like a ball is absent from the keypoints: never invented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import Frame, Keypoint2D, Keypoints2D, PluginContext, PluginError

#: OpenCV HSV ranges [h_lo, s_lo, v_lo, h_hi, s_hi, v_hi] (H in 0..179); h_lo > h_hi wraps.
DEFAULT_HSV = {
    "yellow": [18, 100, 40, 40, 255, 255],
    "red": [170, 100, 40, 8, 255, 255],
    "blue": [95, 100, 40, 130, 255, 255],
    "green": [42, 100, 40, 88, 255, 255],
}
#: Linear colour features (B, G, R weights): the ball's colour against a grey/skin background.
_BALLS = (("yellow", "thumb_tip"), ("red", "index_tip"), ("blue", "wrist"), ("green", None))
_MIN_CONTRAST = 12.0  # DN of ball colour that the background colour cannot explain
_GREEN_TRACK_FRAMES = 15

OPTIONS = {
    **{f"{c}_hsv": Option(list, v, f"HSV range of the {c} ball [h_lo,s_lo,v_lo,h_hi,s_hi,v_hi]; "
                          "H 0..179, h_lo > h_hi wraps around red") for c, v in DEFAULT_HSV.items()},
    "min_radius_px": Option((int, float), 2.0, "smallest apparent ball radius accepted (px)"),
    "max_radius_px": Option((int, float), 80.0, "largest apparent ball radius accepted (px)"),
    "search_scale": Option(int, 2, "downscale factor of the blob search (1 = full resolution)"),
    "ring_px": Option(int, 2, "width (px) of the edge ring measured outside the thresholded blob"),
    "min_confidence": Option((int, float), 0.2, "balls with a lower shape/contrast score are left out"),
}


@dataclass
class Ball:
    u_px: float
    v_px: float
    radius_px: float
    confidence: float
    area_px: float


def _hsv_range(name: str, value: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    if (not isinstance(value, list) or len(value) != 6
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise PluginError(f"color-markers: {name}_hsv must be a list of 6 numbers "
                          f"[h_lo,s_lo,v_lo,h_hi,s_hi,v_hi], got {value!r}")
    h0, s0, v0, h1, s1, v1 = (int(round(x)) for x in value)
    if not (0 <= h0 <= 179 and 0 <= h1 <= 179 and 0 <= s0 <= s1 <= 255 and 0 <= v0 <= v1 <= 255):
        raise PluginError(f"color-markers: {name}_hsv out of range (H 0..179, S and V 0..255 "
                          f"with lo <= hi), got {value!r}")
    if h0 <= h1:
        return [(np.array([h0, s0, v0], np.uint8), np.array([h1, s1, v1], np.uint8))]
    return [(np.array([h0, s0, v0], np.uint8), np.array([179, s1, v1], np.uint8)),
            (np.array([0, s0, v0], np.uint8), np.array([h1, s1, v1], np.uint8))]


def _in_range(hsv: np.ndarray, ranges: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    mask = cv2.inRange(hsv, *ranges[0])
    for lo, hi in ranges[1:]:
        mask |= cv2.inRange(hsv, lo, hi)
    return mask


class ColorMarkers:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.ranges = {c: _hsv_range(c, options[f"{c}_hsv"]) for c in DEFAULT_HSV}
        self.min_r, self.max_r = float(options["min_radius_px"]), float(options["max_radius_px"])
        self.scale, self.ring = int(options["search_scale"]), int(options["ring_px"])
        self.min_conf = float(options["min_confidence"])
        if not 0 < self.min_r < self.max_r:
            raise PluginError("color-markers: need 0 < min_radius_px < max_radius_px")
        if not 1 <= self.scale <= 8 or not 1 <= self.ring <= 20:
            raise PluginError("color-markers: search_scale must be 1..8 and ring_px 1..20")
        self._kernel = np.ones((3, 3), np.uint8)
        self._greens: tuple[np.ndarray, np.ndarray, int] | None = None  # last named pair, seq

    def detect(self, frame: Frame) -> Keypoints2D:
        image = frame.image
        s = self.scale
        height, width = image.shape[:2]
        small = image if s == 1 else cv2.resize(image, (width // s, height // s),
                                                interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        points: dict[str, Keypoint2D] = {}
        greens: list[Ball] = []
        for colour, name in _BALLS:
            want = 2 if name is None else 1
            found = self._find(image, hsv, colour, want)
            if name is None:
                greens = found
            elif found:
                b = found[0]
                points[name] = Keypoint2D(name, b.u_px, b.v_px, b.confidence, b.radius_px)
        for name, b in self._name_greens(greens, points.get("wrist"), frame.seq).items():
            points[name] = Keypoint2D(name, b.u_px, b.v_px, b.confidence, b.radius_px)
        return Keypoints2D(t_ns=frame.t_ns, seq=frame.seq, points=points)

    # -- search and measurement --------------------------------------------------------------

    def _find(self, image: np.ndarray, hsv_small: np.ndarray, colour: str, want: int) -> list[Ball]:
        s = self.scale
        mask = _in_range(hsv_small, self.ranges[colour])
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        min_area = 0.5 * math.pi * (self.min_r / s) ** 2
        max_area = math.pi * (1.5 * self.max_r / s) ** 2
        sized = [(_pixel_area(c), c) for c in contours]
        cands = sorted((x for x in sized if min_area <= x[0] <= max_area), key=lambda x: -x[0])
        balls = []
        for _area, c in cands[: want + 2]:
            x, y, w, h = cv2.boundingRect(c)
            ball = self._measure(image, colour, (x * s, y * s, (x + w) * s, (y + h) * s))
            if ball is not None and ball.confidence >= self.min_conf:
                balls.append(ball)
        balls.sort(key=lambda b: -b.area_px * b.confidence)
        return balls[:want]

    def _measure(self, image: np.ndarray, colour: str, box: tuple[int, int, int, int]) -> Ball | None:
        """Soft-coverage area and centroid of the ball whose search blob spans `box` (full-res)."""
        height, width = image.shape[:2]
        x0, y0, x1, y1 = box
        pad = self.ring + 3 + max(x1 - x0, y1 - y0) // 4
        for _attempt in range(2):
            u0, v0 = max(0, x0 - pad), max(0, y0 - pad)
            u1, v1 = min(width, x1 + pad), min(height, y1 + pad)
            roi = image[v0:v1, u0:u1]
            blob = self._blob(roi, colour, ((x0 + x1) / 2 - u0, (y0 + y1) / 2 - v0))
            if blob is None:
                return None
            bu0, bv0, bw, bh = cv2.boundingRect(blob)
            margin = self.ring + 1
            at_edge = (bu0 < margin, bv0 < margin, bu0 + bw > roi.shape[1] - margin,
                       bv0 + bh > roi.shape[0] - margin)
            at_image_edge = (u0 == 0 and at_edge[0], v0 == 0 and at_edge[1],
                             u1 == width and at_edge[2], v1 == height and at_edge[3])
            if any(at_image_edge):
                return None  # cut by the image border: its area would lie
            if not any(at_edge):
                return self._moments(roi, blob, colour, u0, v0)
            pad *= 2
        return None

    def _blob(self, roi: np.ndarray, colour: str, centre: tuple[float, float]) -> np.ndarray | None:
        """The thresholded blob nearest the search centre, holes filled (uint8 0/1)."""
        mask = _in_range(cv2.cvtColor(roi, cv2.COLOR_BGR2HSV), self.ranges[colour])
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        best = min(contours, key=lambda c: -cv2.pointPolygonTest(c, centre, True))
        blob = np.zeros(mask.shape, np.uint8)
        cv2.drawContours(blob, [best], -1, 1, thickness=cv2.FILLED)
        return blob

    def _moments(self, roi: np.ndarray, blob: np.ndarray, colour: str, u0: int, v0: int) -> Ball | None:
        # the ring reaches 2 px inside the thresholded blob too: a codec's chroma blur moves
        # colour inwards as well as outwards, and only a ring that holds both keeps the area
        core = cv2.erode(blob, self._kernel, iterations=2)  # counted as fully covered
        # the ball's colour is read in the core, or just inside the blob for a tiny ball
        inside = core if core.sum() >= 3 else cv2.erode(blob, self._kernel)
        near = cv2.dilate(blob, self._kernel, iterations=self.ring)
        ring = near > core
        outer = (1 - near).astype(np.float32)
        core_f = core.astype(np.float32)
        n_inside = float(inside.sum())
        if n_inside < 1 or outer.sum() < 4 or not ring.any():
            return None
        pix = roi.astype(np.float32)
        bg = _local_mean(pix, outer, 1.0)
        ball = (pix * inside[..., None]).reshape(-1, 3).sum(axis=0) / n_inside
        cov, separation = _coverage(pix[ring], bg[ring], ball)
        if separation < _MIN_CONTRAST:
            return None
        weight = core_f.copy()
        weight[ring] = np.clip(cov, -0.5, 1.5)
        area = float(weight.sum())
        if area <= 0:
            return None
        radius = math.sqrt(area / math.pi)
        if not self.min_r <= radius <= self.max_r:
            return None
        m = cv2.moments(weight)
        cu, cv = m["m10"] / m["m00"], m["m01"] / m["m00"]
        mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
        spread = math.sqrt(((mu20 - mu02) / 2) ** 2 + mu11**2)
        lam1, lam2 = (mu20 + mu02) / 2 + spread, (mu20 + mu02) / 2 - spread
        axis_ratio = math.sqrt(lam1 / lam2) if lam2 > 1e-9 else math.inf
        # a sphere's image is an ellipse with axis ratio ≤ ~1.15 over a webcam's field; blur
        # and partial occlusion stretch it or cut it, and make the area less trustworthy
        shape = min(1.0, max(0.0, 1.0 - (axis_ratio - 1.15) / 0.85))
        hard = float(blob.sum())
        fill = min(1.0, max(0.0, 1.0 - abs(area / max(hard, 1.0) - 1.0) / 0.5))
        strength = min(1.0, separation / (3 * _MIN_CONTRAST))
        return Ball(u0 + cu, v0 + cv, radius, shape * fill * strength, area)

    # -- naming the two green balls ------------------------------------------------------------

    def _name_greens(self, greens: list[Ball], wrist: Keypoint2D | None, seq: int) -> dict[str, Ball]:
        named: dict[str, Ball] = {}
        pos = [np.array([b.u_px, b.v_px]) for b in greens]
        prev = self._greens if self._greens and seq - self._greens[2] <= _GREEN_TRACK_FRAMES else None
        if len(greens) == 2 and wrist is not None:
            w = np.array([wrist.u_px, wrist.v_px])
            near = int(np.linalg.norm(pos[1] - w) < np.linalg.norm(pos[0] - w))
            named = {"dorsum_1": greens[near], "dorsum_2": greens[1 - near]}
        elif prev is not None and greens:
            p1, p2 = prev[0], prev[1]
            if len(greens) == 2:
                keep = (np.linalg.norm(pos[0] - p1) + np.linalg.norm(pos[1] - p2)
                        <= np.linalg.norm(pos[0] - p2) + np.linalg.norm(pos[1] - p1))
                named = {"dorsum_1": greens[0 if keep else 1], "dorsum_2": greens[1 if keep else 0]}
            else:
                d1, d2 = np.linalg.norm(pos[0] - p1), np.linalg.norm(pos[0] - p2)
                named = {"dorsum_1" if d1 < d2 else "dorsum_2": greens[0]}
        if "dorsum_1" in named and "dorsum_2" in named:
            self._greens = (np.array([named["dorsum_1"].u_px, named["dorsum_1"].v_px]),
                            np.array([named["dorsum_2"].u_px, named["dorsum_2"].v_px]), seq)
        return named


def _pixel_area(contour: np.ndarray) -> float:
    """Pixels enclosed by an external contour (its polygon area misses half the boundary)."""
    return cv2.contourArea(contour) + cv2.arcLength(contour, True) / 2 + 1


def _local_mean(values: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Weighted local mean of (H, W, 3) `values` (normalised convolution); the global weighted
    mean where the weights are too far away to say anything."""
    w3 = weight[..., None]
    num = cv2.GaussianBlur(values * w3, (0, 0), sigma)
    den = cv2.GaussianBlur(weight, (0, 0), sigma)[..., None]
    fallback = (values * w3).reshape(-1, 3).sum(axis=0) / max(float(weight.sum()), 1e-9)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), fallback)


def _coverage(pix: np.ndarray, bg: np.ndarray, ball: np.ndarray) -> tuple[np.ndarray, float]:
    """Fraction of each (N, 3) pixel covered by the ball, invariant to the ball's shading.

    A pixel is c·s·B + (1 − c)·bg: B the ball's colour direction (from its inside), s its
    unknown shading there (the limb of a lit sphere is darker than its centre), bg the local
    background. pix − bg = (c·s)·B − c·bg is linear in (c·s, c), solved per pixel by least
    squares. Also returns how well ball and background colours are told apart (the part of
    B's brightness orthogonal to the background, in DN), for the caller's sanity check."""
    x = pix - bg
    bb = float(ball @ ball)
    bgb = bg @ ball
    gg = np.einsum("ij,ij->i", bg, bg)
    bx = x @ ball
    gx = np.einsum("ij,ij->i", bg, x)
    det = bb * gg - bgb * bgb
    c = (bgb * bx - bb * gx) / np.maximum(det, 1e-6)
    orth = np.sqrt(np.maximum(det, 0.0) / np.maximum(gg, 1e-6))  # |B ⟂ bg|
    return c, float(orth.mean())


def _factory(options: dict[str, Any], ctx: PluginContext) -> ColorMarkers:
    return ColorMarkers(options, ctx)


@hookimpl
def register_detectors(register) -> None:
    register("color-markers", _factory, options=OPTIONS, provides={"markers"},
             summary="HSV colour-ball detector: sub-pixel centre and apparent radius (DESIGN §9)")
