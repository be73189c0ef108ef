"""Synthetic board views with known intrinsics and distortion, for the calibration tests.

Each output pixel is traced back through the distortion model (undistortPointsIter, once per
camera) to a ray, intersected with the board plane and sampled from a high-resolution board
texture; rendering at twice the resolution and area-averaging gives anti-aliased edges.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge_agent.calibration.board import BoardSpec
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import Frame, SourceEnded

SIZE = (640, 480)
K_TRUE = np.array([[800.0, 0.0, 331.0], [0.0, 806.0, 236.5], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.22, 0.09, 0.0008, -0.0012, 0.0])
SS = 2  # supersampling


def texture(spec: BoardSpec, px_per_square: int = 40) -> tuple[np.ndarray, float, np.ndarray]:
    """Board image, mm per texture pixel, texture coordinate of the board origin."""
    P = px_per_square
    if spec.charuco:
        margin = P
        img = spec.charuco_board().generateImage(
            (spec.cols * P + 2 * margin, spec.rows * P + 2 * margin), marginSize=margin,
            borderBits=1)
        origin = np.array([margin - 0.5, margin - 0.5])
    else:
        nx, ny = spec.cols + 1, spec.rows + 1
        img = np.full(((ny + 2) * P, (nx + 2) * P), 255, np.uint8)
        for j in range(ny):
            for i in range(nx):
                if (i + j) % 2 == 0:
                    img[P + j * P:P + (j + 1) * P, P + i * P:P + (i + 1) * P] = 0
        origin = np.array([2 * P - 0.5, 2 * P - 0.5])  # first inner corner
    return img, spec.square_mm / P, origin


class Renderer:
    def __init__(self, spec: BoardSpec, K=K_TRUE, dist=DIST_TRUE, size=SIZE):
        self.spec, self.K, self.dist, self.size = spec, K, dist, size
        self.tex, self.mm_per_px, self.origin = texture(spec)
        w, h = size
        us, vs = np.meshgrid((np.arange(w * SS) - 0.5 * (SS - 1)) / SS,
                             (np.arange(h * SS) - 0.5 * (SS - 1)) / SS)
        pts = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rays = cv2.undistortPoints(pts, K, dist, criteria=crit).reshape(-1, 2)
        self.rays = np.column_stack([rays, np.ones(len(rays))])

    def board_size_mm(self) -> np.ndarray:
        s = self.spec
        n = np.array([s.cols, s.rows]) if s.charuco else np.array([s.cols - 1, s.rows - 1])
        return n * s.square_mm

    def render(self, rvec, tvec, *, blur_sigma=0.0, rng=None, gradient=True) -> np.ndarray:
        R = cv2.Rodrigues(np.asarray(rvec, float))[0]
        t = np.asarray(tvec, float).ravel()
        Rt_r = self.rays @ R  # rows: R^T ray
        s = (R.T @ t)[2] / Rt_r[:, 2]
        Xb = s[:, None] * Rt_r - R.T @ t
        w, h = self.size
        mx = (self.origin[0] + Xb[:, 0] / self.mm_per_px).reshape(h * SS, w * SS)
        my = (self.origin[1] + Xb[:, 1] / self.mm_per_px).reshape(h * SS, w * SS)
        bad = (s <= 0).reshape(h * SS, w * SS)
        mx[bad] = -1e6
        big = cv2.remap(self.tex, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=150)
        img = cv2.resize(big, self.size, interpolation=cv2.INTER_AREA).astype(np.float32)
        if gradient:  # uneven lighting
            yy, xx = np.mgrid[0:h, 0:w]
            img = img * (0.75 + 0.25 * xx / w) + 10 * yy / h
        if blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
        if rng is not None:
            img = img + rng.normal(0, 2.0, img.shape)
        gray = np.clip(img, 0, 255).astype(np.uint8)
        return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)

    def poses(self, n: int, rng: np.random.Generator, max_tilt_deg: float = 40.0):
        """Board poses with every corner inside the image, spread over the image."""
        out = []
        obj = self._corner_points()
        w, h = self.size
        while len(out) < n:
            tilt = math.radians(rng.uniform(10, max_tilt_deg))
            axis_angle = rng.uniform(0, 2 * math.pi)
            spin = rng.uniform(-0.3, 0.3)
            axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
            R = cv2.Rodrigues(axis * tilt)[0] @ cv2.Rodrigues(np.array([0, 0, spin]))[0]
            z = rng.uniform(300, 520)
            target = rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h])
            centre = np.linalg.solve(self.K, [target[0], target[1], 1.0]) * z
            t = centre - R @ np.append(self.board_size_mm() / 2, 0.0)
            rvec = cv2.Rodrigues(R)[0].ravel()
            proj, _ = cv2.projectPoints(obj, rvec, t, self.K, self.dist)
            proj = proj.reshape(-1, 2)
            if np.all(proj > 15) and np.all(proj[:, 0] < w - 16) and np.all(proj[:, 1] < h - 16):
                out.append((rvec, t))
        return out

    def _corner_points(self) -> np.ndarray:
        size = self.board_size_mm()
        m = self.spec.square_mm  # keep the outer squares inside too
        return np.array([[-m, -m, 0], [size[0] + m, -m, 0], [-m, size[1] + m, 0],
                         [size[0] + m, size[1] + m, 0]], dtype=np.float64)


class BoardCamera:
    """A live source that shows the board in a new pose every few frames."""

    def __init__(self, options, ctx):
        spec = BoardSpec(options["cols"], options["rows"], options["square_mm"])
        self.renderer = Renderer(spec)
        rng = np.random.default_rng(options["seed"])
        self.poses = self.renderer.poses(options["n_poses"], rng)
        self.frames_per_pose = options["frames_per_pose"]
        self.rng = rng
        self.seq = 0
        self.opened = False
        self.cache: dict[int, np.ndarray] = {}

    def open(self):
        self.opened = True

    def read(self, timeout_s):
        k = self.seq // self.frames_per_pose
        if k >= len(self.poses):
            raise SourceEnded()
        if k not in self.cache:
            self.cache = {k: self.renderer.render(*self.poses[k], rng=self.rng)}
        frame = Frame(image=self.cache[k], t_ns=self.seq * 33_000_000, seq=self.seq)
        self.seq += 1
        return frame

    def close(self):
        self.opened = False


@hookimpl
def register_sources(register):
    register("board-camera", BoardCamera, summary="test camera showing a chessboard",
             options={"cols": Option(int, 9, ""), "rows": Option(int, 6, ""),
                      "square_mm": Option(float, 25.0, ""), "seed": Option(int, 0, ""),
                      "n_poses": Option(int, 20, ""), "frames_per_pose": Option(int, 2, "")})
