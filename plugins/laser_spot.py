"""Detector "laser-spot": sub-pixel centre of a laser pointer's dot, for the laser calibration.

Finding the dot and measuring it are separate steps. To find it, the score is the laser
colour's excess over the brighter of the other two channels (grey, white and skin-coloured
surfaces score near zero however bright they are); a small saturated core ringed by laser
colour counts as full score (a white highlight without that ring does not), large clipped
areas count as nothing (one clipped channel fakes colour); a white top-hat (score minus its
opening with a disc wider than any dot) removes coloured structure larger than a dot and
slow illumination gradients. The peak must stand out absolutely (`min_contrast`, DN) and
against the frame's own top-hat noise (`min_snr`, robust sigma). To measure it, the laser
channel itself is used (its profile is the dot's, clipped or not) over a plane fitted to the
window's rim: the centre is the centroid above half the rise, weighted by the height over
that level. A frame without a dot, or one overexposed around the candidate, gives no keypoint
rather than the best-looking pixel.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import Frame, Keypoint2D, Keypoints2D, PluginContext, PluginError

NAME = "laser_spot"
_CHANNELS = {"red": 2, "green": 1}  # BGR index of the laser colour
_SATURATED = 250  # DN

OPTIONS = {
    "color": Option(str, "red", "laser colour: red or green", choices=tuple(_CHANNELS)),
    "max_radius_px": Option(int, 10, "largest dot radius expected (px); sets the top-hat size"),
    "min_contrast": Option(float, 40.0, "least colour excess of the dot over its surroundings (DN)"),
    "min_snr": Option(float, 8.0, "least peak over the frame's robust top-hat noise (sigmas)"),
}


class LaserSpotDetector:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.channel = _CHANNELS[options["color"]]
        self.max_radius = int(options["max_radius_px"])
        if self.max_radius < 1:
            raise PluginError("laser-spot: max_radius_px must be at least 1")
        self.min_contrast = float(options["min_contrast"])
        self.min_snr = float(options["min_snr"])
        d = 2 * self.max_radius + 3
        self.tophat_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
        self.rim_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

    def score(self, image: np.ndarray) -> np.ndarray:
        """Background-free colour excess (DN).

        All in uint8: the excess is a saturating difference of whole numbers 0-255, and the
        top-hat (min, max and a difference that cannot go negative) gives the same values as
        in float32, about 1.6x faster over a 1280x720 frame.
        """
        channels = cv2.split(image)
        laser = channels[self.channel]
        o1, o2 = (channels[c] for c in range(3) if c != self.channel)
        excess = cv2.subtract(laser, cv2.max(o1, o2))
        sat = laser >= _SATURATED
        if sat.any():
            # a saturated core whose rim touches strong laser colour is the dot's centre, not
            # a white highlight: give it the full score instead of its ~0 colour excess
            _, labels, stats, _ = cv2.connectedComponentsWithStats(sat.astype(np.uint8))
            rim = cv2.dilate((excess >= self.min_contrast).astype(np.uint8), self.rim_kernel)
            touching = np.unique(labels[(rim > 0) & sat])
            small = stats[:, cv2.CC_STAT_AREA] <= math.pi * self.max_radius ** 2
            cores = [k for k in touching if k > 0 and small[k]]
            if cores:
                excess[np.isin(labels, cores)] = _SATURATED
            # a large saturated area is overexposed background: its colour excess is an
            # artefact of one clipped channel, not laser light
            large = np.flatnonzero(~small)
            large = large[large > 0]
            if len(large):
                clipped = cv2.dilate(np.isin(labels, large).astype(np.uint8), self.rim_kernel)
                excess[clipped > 0] = 0
        top = cv2.morphologyEx(excess, cv2.MORPH_TOPHAT, self.tophat_kernel)
        return top.astype(np.float32)

    def locate(self, image: np.ndarray) -> tuple[float, float, float, float] | None:
        """(u, v, confidence, radius) of the dot, or None."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise PluginError("laser-spot: needs a colour (BGR) image")
        top = self.score(image)
        smooth = cv2.GaussianBlur(top, (0, 0), 1.0)  # a lone hot pixel is not a dot
        _, peak, _, (x0, y0) = cv2.minMaxLoc(smooth)
        sample = smooth[::4, ::4]
        med = float(np.median(sample))
        sigma = 1.4826 * float(np.median(np.abs(sample - med))) + 1e-3
        snr = (peak - med) / sigma
        if peak < self.min_contrast or snr < self.min_snr:
            return None
        r = self.max_radius + 2
        h, w = top.shape
        xa, xb, ya, yb = max(0, x0 - r), min(w, x0 + r + 1), max(0, y0 - r), min(h, y0 + r + 1)
        # Centre from the laser channel itself (its profile is the dot's, clipped or not),
        # over a plane fitted to the window's rim as the local background.
        win = image[ya:yb, xa:xb, self.channel].astype(np.float64)
        ys, xs = np.mgrid[ya:yb, xa:xb]
        rim = np.zeros(win.shape, bool)
        rim[[0, -1], :] = True
        rim[:, [0, -1]] = True
        if np.mean(win[rim] >= _SATURATED) > 0.2:
            return None  # overexposed around the candidate: nothing can be measured here
        A = np.column_stack([xs[rim], ys[rim], np.ones(rim.sum())])
        plane = np.linalg.lstsq(A, win[rim], rcond=None)[0]
        lit = win - (plane[0] * xs + plane[1] * ys + plane[2])
        rise = float(lit.max())
        if rise < self.min_contrast:
            return None  # not brighter than its surroundings in the laser's own channel
        weight = np.maximum(lit - 0.5 * rise, 0)
        _, labels = cv2.connectedComponents((weight > 0).astype(np.uint8))
        blob = labels == labels[y0 - ya, x0 - xa]
        if not blob.any() or labels[y0 - ya, x0 - xa] == 0:
            return None
        weight = np.where(blob, weight, 0)
        area = float(blob.sum())
        if area > math.pi * (self.max_radius + 1) ** 2 or blob[[0, -1], :].any() \
                or blob[:, [0, -1]].any():
            return None  # larger than any dot: a coloured object, not the laser
        total = float(weight.sum())
        u = float((weight * xs).sum() / total)
        v = float((weight * ys).sum() / total)
        # a second lit blob of similar strength makes the choice doubtful
        others = top.copy()
        cv2.circle(others, (x0, y0), r, 0, -1)
        second = float(cv2.GaussianBlur(others, (0, 0), 1.0).max())
        ambiguity = min(1.0, max(0.0, (second - med) / max(peak - med, 1e-6)))
        confidence = (1 - math.exp(-(snr - self.min_snr) / self.min_snr)) * (1 - ambiguity)
        return u, v, max(0.0, min(1.0, confidence)), math.sqrt(area / math.pi)

    def detect(self, frame: Frame) -> Keypoints2D:
        out = Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)
        found = self.locate(frame.image)
        if found is not None:
            u, v, conf, radius = found
            out.points[NAME] = Keypoint2D(NAME, u, v, confidence=conf, radius_px=radius)
        return out


def _factory(options: dict[str, Any], ctx: PluginContext) -> LaserSpotDetector:
    return LaserSpotDetector(options, ctx)


@hookimpl
def register_detectors(register) -> None:
    register("laser-spot", _factory, options=OPTIONS, provides={"laser_spot"},
             summary="laser pointer dot: colour excess, top-hat, sub-pixel centroid")
