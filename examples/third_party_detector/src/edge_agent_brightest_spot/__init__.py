"""brightest-spot: one keypoint at the brightest blob of the frame.

A detector needs only what edge-agent's hook specifications and public types offer: a
`register_detectors` hook, a factory taking `(options, ctx)`, and an object whose
`detect(frame)` returns `Keypoints2D`. Nothing here is known to the edge-agent core.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import Frame, Keypoint2D, Keypoints2D, PluginError

__version__ = "0.1.0"

OPTIONS = {
    "name": Option(str, "index_tip", "keypoint name to report the spot as"),
    "threshold": Option(int, 240, "grey level a pixel must reach to be part of the spot",
                        at_least=0, at_most=255),
    "blur_px": Option(int, 3, "Gaussian blur kernel (odd, px) against single hot pixels; 1 = none",
                      at_least=1),
    "min_area_px": Option(int, 5, "smaller bright blobs are noise", at_least=1),
}


@hookimpl
def register_detectors(register):
    register("brightest-spot", BrightestSpot, options=OPTIONS,
             summary="the brightest blob (LED or reflective dot) as one keypoint")


class BrightestSpot:
    def __init__(self, options, ctx):
        # the host has checked each option's type and bounds; oddness is this plugin's own rule
        if options["blur_px"] % 2 == 0:
            raise PluginError("brightest-spot: blur_px must be odd")
        self.options = options

    def detect(self, frame: Frame) -> Keypoints2D:
        out = Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)
        grey = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
        if self.options["blur_px"] > 1:
            k = self.options["blur_px"]
            grey = cv2.GaussianBlur(grey, (k, k), 0)
        mask = (grey >= self.options["threshold"]).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return out
        areas = stats[1:, cv2.CC_STAT_AREA]
        best = 1 + int(np.argmax(areas))
        area = int(stats[best, cv2.CC_STAT_AREA])
        if area < self.options["min_area_px"]:
            return out
        # intensity-weighted centroid: sub-pixel, and pixel centres at integers as the core wants
        vs, us = np.nonzero(labels == best)
        w = grey[vs, us].astype(float) - self.options["threshold"] + 1.0
        u_px, v_px = float(us @ w / w.sum()), float(vs @ w / w.sum())
        # a second blob nearly as large means the spot is ambiguous
        confidence = 1.0 if len(areas) == 1 else float(1.0 - np.sort(areas)[-2] / area)
        name = self.options["name"]
        out.points[name] = Keypoint2D(name, u_px, v_px, confidence,
                                      radius_px=float(np.sqrt(area / np.pi)))
        return out
