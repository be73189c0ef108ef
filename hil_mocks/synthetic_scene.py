"""Synthetic reach-to-grasp scene of the study's marker glove, with exact ground truth.

Every movement is a chain of minimum-jerk segments, so the true position and velocity of each
ball are closed-form at any time: detectors, estimators and metrics are judged against numbers,
not against another estimate. The image is rendered from the same geometry: each ball is the
exact perspective image of a sphere (an ellipse off-axis), integrated over each pixel's area
(4×4 supersampling) so its apparent size has no renderer bias, composited over a pre-rendered
table and a glove blob in depth order, shaded, optionally motion-blurred and overlaid with
seeded sensor noise. Truth is in the camera frame (DESIGN §4: x right, y down, z forward, mm).

The task follows the study (thesis, ch. 3): after GO the subject reacts, reaches to a dowel,
grasps, lifts, holds, puts it down, releases and returns to the start, then rests until the
next GO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import cv2
import numpy as np

from edge_agent.kinematics import KinematicsParams, compute, trial_metrics
from edge_agent.types import MARKER_NAMES

# -- the glove (hand frame: x along the hand, y to the thumb side, z up; mm; origin = wrist ball)

#: BGR colour of each ball, fully lit.
BALL_COLOURS_BGR = {
    "thumb_tip": (30.0, 205.0, 235.0),  # yellow
    "index_tip": (45.0, 40.0, 215.0),  # red
    "wrist": (205.0, 95.0, 30.0),  # blue
    "dorsum_1": (55.0, 185.0, 45.0),  # green
    "dorsum_2": (55.0, 185.0, 45.0),  # green
}
GLOVE_BGR = (165.0, 190.0, 222.0)
_DORSUM_1 = np.array([30.0, -22.0, 18.0])  # nearer to the wrist ball than dorsum_2
_DORSUM_DIR = np.array([0.5, -math.sqrt(3) / 2, 0.0])
_DIGIT_MID = np.array([100.0, -5.0, -10.0])
_APERTURE_DIR = np.array([-0.25, 1.0, 0.2]) / np.linalg.norm([-0.25, 1.0, 0.2])
# glove outline for drawing only (hand frame, mm)
_PALM = np.array([(-12, 8, -6), (-12, -62, -6), (35, -80, 0), (75, -72, 2), (88, -14, 2), (50, 24, 0)], float)
_FOREARM = np.array([(-12, 8, -6), (-700, 14, -10), (-700, -70, -10), (-12, -62, -6)], float)
_KNUCKLES = np.array([(88, -14, 2), (82, -36, 2), (76, -54, 2), (68, -70, 2)], float)  # index..pinky
_THUMB_BASE = np.array([40.0, 20.0, 0.0])
#: Wrist ball at rest, table frame (x towards the target, y left, z up, mm).
WRIST_REST_TABLE_MM = np.array([0.0, 0.0, 45.0])

# -- the camera: above the table, looking down at the workspace, image x along the reach
_CAMERA_CENTRE_TABLE_MM = np.array([150.0, -60.0, 560.0])
_CAMERA_LOOK_AT_TABLE_MM = np.array([190.0, 0.0, 30.0])
HFOV_DEG = 60.0

# -- task timing after the reach (s) and amplitudes (mm): grasp settle, lift, hold, put down,
#    release, return
_SETTLE_S, _LIFT_S, _HOLD_S, _DOWN_S, _RELEASE_S, _RETURN_S = 0.25, 0.6, 0.6, 0.6, 0.3, 1.0
_RELEASE_OPEN_MM = 15.0
#: Longest task after GO (max reaction + max movement + the phases above) plus a rest margin.
MIN_PERIOD_S = 0.40 + 1.10 + _SETTLE_S + _LIFT_S + _HOLD_S + _DOWN_S + _RELEASE_S + _RETURN_S + 0.65

_LIGHT_DIR_CAM = np.array([-0.3, -0.6, -0.75]) / np.linalg.norm([-0.3, -0.6, -0.75])
_NOISE_PAD = 64
_SUPERSAMPLE = 4


def min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and ds/dτ on τ ∈ [0, 1] (clipped)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2), 30 * tau**2 * (1 - tau) ** 2


def min_jerk_threshold_fraction(threshold_mm_s: float, distance_mm: float, duration_s: float) -> float:
    """The τ < 0.5 at which a minimum-jerk movement's speed first reaches `threshold_mm_s`."""
    k = threshold_mm_s * duration_s / (30.0 * distance_mm)  # τ²(1−τ)² = k
    return 0.5 - math.sqrt(0.25 - math.sqrt(k))


class _Path:
    """A value (vector) that holds still except during its minimum-jerk segments."""

    def __init__(self, start: Iterable[float]) -> None:
        self._start = np.atleast_1d(np.asarray(start, dtype=float))
        self._end = self._start.copy()
        self._t_last = -math.inf
        self._segs: list[tuple[float, float, np.ndarray, np.ndarray]] = []
        self._arrays: tuple[np.ndarray, ...] | None = None

    def to(self, t0: float, t1: float, target: Iterable[float]) -> None:
        if t0 < self._t_last - 1e-12 or t1 <= t0:
            raise ValueError("segments must be in time order and of positive duration")
        target = np.atleast_1d(np.asarray(target, dtype=float))
        self._segs.append((t0, t1, self._end.copy(), target))
        self._end, self._t_last, self._arrays = target, t1, None

    def eval(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Value and rate (per second), each (N, D), at times `t_s` (N,)."""
        if self._arrays is None:
            t0 = np.array([s[0] for s in self._segs])
            t1 = np.array([s[1] for s in self._segs])
            v0 = np.array([s[2] for s in self._segs]).reshape(len(t0), -1)
            v1 = np.array([s[3] for s in self._segs]).reshape(len(t0), -1)
            self._arrays = (t0, t1, v0, v1)
        t0, t1, v0, v1 = self._arrays
        n = len(t_s)
        value = np.broadcast_to(self._start, (n, len(self._start))).copy()
        rate = np.zeros_like(value)
        if len(t0) == 0:
            return value, rate
        seg = np.searchsorted(t0, t_s, side="right") - 1
        on = seg >= 0
        s_idx = seg[on]
        dur = t1[s_idx] - t0[s_idx]
        tau = (t_s[on] - t0[s_idx]) / dur
        blend, dblend = min_jerk(tau)
        moving = (tau > 0) & (tau < 1)
        delta = v1[s_idx] - v0[s_idx]
        value[on] = v0[s_idx] + delta * blend[:, None]
        rate[on] = delta * (dblend * moving / dur)[:, None]
        return value, rate


@dataclass(frozen=True)
class TrialPlan:
    """The drawn parameters of one trial and the analytic facts that follow from them."""

    index: int
    go_s: float
    reaction_s: float
    reach_mm: float
    movement_s: float
    peak_aperture_mm: float
    peak_aperture_frac: float
    grasp_aperture_mm: float
    heading_deg: float
    end_s: float  # hand back at rest

    @property
    def onset_s(self) -> float:
        return self.go_s + self.reaction_s

    @property
    def analytic_peak_speed_mm_s(self) -> float:
        """Peak of a minimum-jerk speed profile: 15/8 · distance / duration."""
        return 1.875 * self.reach_mm / self.movement_s


@dataclass(frozen=True)
class BallOutline:
    """The exact image of one ball: the outline ellipse and where the sphere's centre projects."""

    name: str
    centre_u_px: float  # centre of the outline ellipse
    centre_v_px: float
    radius_px: float  # equivalent radius sqrt(a·b): same area as the ellipse
    semi_major_px: float
    semi_minor_px: float
    proj_u_px: float  # image of the sphere's centre (differs from the outline centre off-axis)
    proj_v_px: float
    depth_mm: float


@dataclass
class Scenario:
    """A seeded session of reach-to-grasp trials with the marker glove (DESIGN §9)."""

    n_trials: int = 5
    period_s: float = 8.0  # GO to GO
    first_go_s: float = 1.5
    seed: int = 0
    ball_diameter_mm: float = 10.0
    green_spacing_mm: float = 40.0
    noise_sigma: float = 2.0  # sensor noise, DN
    exposure_s: float = 0.0  # > 0 renders motion blur of the balls over a centred exposure
    rest_aperture_mm: float = 25.0
    lift_mm: float = 60.0
    trials: list[TrialPlan] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.n_trials < 1:
            raise ValueError("n_trials must be at least 1")
        if self.period_s < MIN_PERIOD_S:
            raise ValueError(f"period_s must be at least {MIN_PERIOD_S:.2f} s "
                             "(the longest trial plus a rest)")
        if self.first_go_s < 0:
            raise ValueError("first_go_s must not be negative")
        if self.ball_diameter_mm <= 0 or self.green_spacing_mm <= self.ball_diameter_mm:
            raise ValueError("ball_diameter_mm must be positive and smaller than green_spacing_mm")
        if self.exposure_s < 0 or self.noise_sigma < 0:
            raise ValueError("exposure_s and noise_sigma must not be negative")
        self._build()
        self._cache: dict[tuple[str, int, int], np.ndarray] = {}
        centre, look = _CAMERA_CENTRE_TABLE_MM, _CAMERA_LOOK_AT_TABLE_MM
        z = (look - centre) / np.linalg.norm(look - centre)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        self.T_table_cam = np.eye(4)
        self.T_table_cam[:3, :3] = np.column_stack([x, y, z])
        self.T_table_cam[:3, 3] = centre
        self.T_cam_table = np.linalg.inv(self.T_table_cam)

    # -- the plan ------------------------------------------------------------------------------

    def _build(self) -> None:
        rng = np.random.default_rng(self.seed)
        self._wrist = _Path(WRIST_REST_TABLE_MM)
        self._yaw = _Path([0.0])
        self._aperture = _Path([self.rest_aperture_mm])
        self.trials = []
        for i in range(self.n_trials):
            go = self.first_go_s + i * self.period_s
            rt, dist, mt = rng.uniform(0.25, 0.40), rng.uniform(250, 320), rng.uniform(0.8, 1.1)
            peak, frac = rng.uniform(70, 100), rng.uniform(0.60, 0.75)
            grasp, heading = peak - rng.uniform(15, 25), rng.uniform(-8, 8)
            h = math.radians(heading)
            target = WRIST_REST_TABLE_MM + dist * np.array([math.cos(h), math.sin(h), 0.0])
            on = go + rt
            self._wrist.to(on, on + mt, target)
            self._yaw.to(on, on + mt, [h])
            self._aperture.to(on, on + frac * mt, [peak])
            self._aperture.to(on + frac * mt, on + mt, [grasp])
            t = on + mt + _SETTLE_S
            self._wrist.to(t, t + _LIFT_S, target + [0, 0, self.lift_mm])
            t += _LIFT_S + _HOLD_S
            self._wrist.to(t, t + _DOWN_S, target)
            t += _DOWN_S
            self._aperture.to(t, t + _RELEASE_S, [grasp + _RELEASE_OPEN_MM])
            t += _RELEASE_S
            self._wrist.to(t, t + _RETURN_S, WRIST_REST_TABLE_MM)
            self._yaw.to(t, t + _RETURN_S, [0.0])
            self._aperture.to(t, t + _RETURN_S, [self.rest_aperture_mm])
            self.trials.append(TrialPlan(i, go, rt, dist, mt, peak, frac, grasp, heading,
                                         t + _RETURN_S))

    @property
    def go_times_s(self) -> list[float]:
        return [tr.go_s for tr in self.trials]

    @property
    def end_s(self) -> float:
        """Scene end: one period after the last GO."""
        return self.trials[-1].go_s + self.period_s

    # -- ground truth ----------------------------------------------------------------------------

    def _local(self, aperture: np.ndarray) -> dict[str, np.ndarray]:
        """Ball offsets in the hand frame, (N, 3), and their derivative w.r.t. aperture."""
        n = len(aperture)
        half = 0.5 * aperture[:, None] * _APERTURE_DIR
        d1 = np.broadcast_to(_DORSUM_1, (n, 3))
        return {
            "thumb_tip": _DIGIT_MID + half,
            "index_tip": _DIGIT_MID - half,
            "wrist": np.zeros((n, 3)),
            "dorsum_1": d1,
            "dorsum_2": d1 + self.green_spacing_mm * _DORSUM_DIR,
        }

    def _state(self, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """Wrist (table frame), hand yaw and aperture with their rates at times `t_s`."""
        w, dw = self._wrist.eval(t_s)
        yaw, dyaw = (a[:, 0] for a in self._yaw.eval(t_s))
        ap, dap = (a[:, 0] for a in self._aperture.eval(t_s))
        return w, dw, yaw, dyaw, ap, dap

    def _truth(self, t_s: np.ndarray, with_velocity: bool, state: tuple | None = None
               ) -> tuple[dict, dict]:
        w, dw, yaw, dyaw, ap, dap = state if state is not None else self._state(t_s)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.zeros((len(t_s), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
        drot = np.zeros_like(rot)  # d rot / d yaw
        drot[:, 0, 0], drot[:, 0, 1], drot[:, 1, 0], drot[:, 1, 1] = -s, -c, c, -s
        r_ct, t_ct = self.T_cam_table[:3, :3], self.T_cam_table[:3, 3]
        dlocal = {"thumb_tip": 0.5 * _APERTURE_DIR, "index_tip": -0.5 * _APERTURE_DIR}
        pos, vel = {}, {}
        for name, off in self._local(ap).items():
            p_table = w + np.einsum("nij,nj->ni", rot, off)
            pos[name] = p_table @ r_ct.T + t_ct
            if with_velocity:
                v_table = dw + dyaw[:, None] * np.einsum("nij,nj->ni", drot, off)
                if name in dlocal:
                    v_table += dap[:, None] * np.einsum("nij,j->ni", rot, dlocal[name])
                vel[name] = v_table @ r_ct.T
        return pos, vel

    def truth_points_mm(self, t_s: float | np.ndarray) -> dict[str, np.ndarray]:
        """Camera-frame centre of every ball: (3,) for a scalar time, (N, 3) for an array."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        pos, _ = self._truth(t, with_velocity=False)
        return {k: v[0] for k, v in pos.items()} if np.ndim(t_s) == 0 else pos

    def truth_velocity_mm_s(self, t_s: float | np.ndarray, name: str) -> np.ndarray:
        """Camera-frame velocity of ball `name` (mm/s), analytic."""
        if name not in MARKER_NAMES:
            raise KeyError(f"unknown ball {name!r}; balls: {', '.join(MARKER_NAMES)}")
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        _, vel = self._truth(t, with_velocity=True)
        return vel[name][0] if np.ndim(t_s) == 0 else vel[name]

    def truth_metrics(self, trial_index: int, params: KinematicsParams = KinematicsParams(), *,
                      pre_roll_s: float = 1.0, duration_s: float = 6.0, rate_hz: float = 1000.0
                      ) -> dict[str, float | None]:
        """The core's metrics of the noiseless truth sampled densely over the trial's span."""
        go = self.trials[trial_index].go_s
        t = np.arange(go - pre_roll_s, go + duration_s, 1.0 / rate_hz)
        p = self.truth_points_mm(t)
        k = compute(t, p["thumb_tip"], p["index_tip"], p["wrist"], params)
        return trial_metrics(k, go, params)

    # -- camera --------------------------------------------------------------------------------

    @staticmethod
    def intrinsics(width: int, height: int) -> np.ndarray:
        """A plain webcam: 60° horizontal field of view, square pixels, centred, no distortion."""
        f = (width / 2) / math.tan(math.radians(HFOV_DEG) / 2)
        return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])

    def camera_calibration(self, width: int, height: int) -> dict:
        """The camera JSON of DESIGN §8 for this scene's camera."""
        return {
            "image_size": [int(width), int(height)],
            "K": self.intrinsics(width, height).tolist(),
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
            "rms_px": 0.0,
            "per_view_rms_px": [],
            "T_table_cam": self.T_table_cam.tolist(),
        }

    def outlines_px(self, t_s: float, width: int, height: int) -> dict[str, BallOutline]:
        """The exact image of every ball at `t_s` (no motion blur)."""
        k = self.intrinsics(width, height)
        out = {}
        for name, c in self.truth_points_mm(t_s).items():
            q = _sphere_conic(c, self.ball_diameter_mm / 2, np.linalg.inv(k))
            uc, vc, a, b = _ellipse(q)
            proj = k @ c
            out[name] = BallOutline(name, uc, vc, math.sqrt(a * b), a, b, proj[0] / proj[2],
                                    proj[1] / proj[2], float(c[2]))
        return out

    # -- rendering -----------------------------------------------------------------------------

    def render(self, t_s: float, width: int = 640, height: int = 480, *,
               hidden: Iterable[str] = (), draw_hand: bool = True) -> np.ndarray:
        """The BGR uint8 camera image at scene time `t_s`; the same (t, size, seed) gives the
        same image. `hidden` balls are left out (as if occluded); `draw_hand=False` leaves the
        glove out too, for an empty table."""
        hidden = set(hidden)
        img = self._background(width, height).copy()
        k = self.intrinsics(width, height)
        k_inv = np.linalg.inv(k)
        if self.exposure_s > 0:  # 7 instants across an exposure centred on t; the 4th is t
            times = t_s + self.exposure_s * ((np.arange(7) + 0.5) / 7 - 0.5)
        else:
            times = np.array([float(t_s)])
        state = self._state(times)
        if draw_hand:
            mid = len(times) // 2
            self._draw_glove(img, state[0][mid], float(state[2][mid]), float(state[4][mid]), k)
        centres, _ = self._truth(times, with_velocity=False, state=state)
        order = sorted((n for n in centres if n not in hidden), key=lambda n: -centres[n][:, 2].mean())
        for name in order:
            self._draw_ball(img, centres[name], BALL_COLOURS_BGR[name], k, k_inv)
        if self.noise_sigma > 0:
            self._add_noise(img, t_s)
        return img

    def _background(self, width: int, height: int) -> np.ndarray:
        key = ("bg", width, height)
        if key not in self._cache:
            rng = np.random.default_rng([self.seed, width, height])
            yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
            light = 0.78 + 0.3 * np.exp(-(((xx - 0.35 * width) ** 2 + (yy - 0.3 * height) ** 2)
                                          / (2 * (0.55 * width) ** 2)))
            texture = np.zeros((height, width), np.float32)
            for sigma, amp in ((1.0, 3.0), (4.0, 4.0), (16.0, 5.0)):
                layer = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32),
                                         (0, 0), sigma)
                texture += amp * layer / (layer.std() + 1e-9)
            base = np.array([176.0, 181.0, 186.0], np.float32)
            img = (base[None, None, :] + texture[..., None]) * light[..., None]
            bg = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            k = self.intrinsics(width, height)
            for trial in self.trials[:1]:
                h = math.radians(trial.heading_deg)
                # tape on the table: the start position and the object's place, where the
                # digits close on it at a mean reach
                grip = 285.0 + _DIGIT_MID[0]
                for centre, size in ((WRIST_REST_TABLE_MM * [1, 1, 0], 30.0),
                                     (np.array([grip * math.cos(h), grip * math.sin(h), 0.0]), 40.0)):
                    for axis in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
                        ends = [self._project_table(centre + s * size / 2 * axis, k) for s in (-1, 1)]
                        thick = max(1, int(round(12.0 * k[0, 0] / 560.0)))
                        cv2.line(bg, _fixed(ends[0]), _fixed(ends[1]), (70, 72, 75), thick,
                                 cv2.LINE_AA, shift=4)
            self._cache[key] = bg
        return self._cache[key]

    def _project_table(self, p_table: np.ndarray, k: np.ndarray) -> np.ndarray:
        p = self.T_cam_table[:3, :3] @ p_table + self.T_cam_table[:3, 3]
        q = k @ p
        return q[:2] / q[2]

    def _draw_glove(self, img: np.ndarray, wrist: np.ndarray, yaw: float, aperture: float,
                    k: np.ndarray) -> None:
        """A flat glove-coloured hand and forearm under the balls (balls sit on the glove)."""
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        r_ct, t_ct = self.T_cam_table[:3, :3], self.T_cam_table[:3, 3]
        thumb = _DIGIT_MID + 0.5 * aperture * _APERTURE_DIR
        index = _DIGIT_MID - 0.5 * aperture * _APERTURE_DIR
        tips = [index if i == 0 else kn + 0.85 * (index - _KNUCKLES[0]) for i, kn in enumerate(_KNUCKLES)]
        local = np.vstack([_FOREARM, _PALM, _KNUCKLES, tips, [_THUMB_BASE, thumb]])
        cam = (wrist + local @ rot.T) @ r_ct.T + t_ct
        proj = cam @ k.T
        px = np.rint(proj[:, :2] / proj[:, 2:] * 16).astype(np.int32)  # 4-bit fixed point
        nf, npalm, nk = len(_FOREARM), len(_PALM), len(_KNUCKLES)
        colour = GLOVE_BGR
        cv2.fillConvexPoly(img, px[:nf], colour, cv2.LINE_AA, shift=4)
        cv2.fillConvexPoly(img, px[nf:nf + npalm], colour, cv2.LINE_AA, shift=4)
        width_px = max(2, int(round(17.0 * k[0, 0] / float(cam[nf, 2]))))
        base = nf + npalm
        for i in range(nk):
            cv2.line(img, tuple(px[base + i]), tuple(px[base + nk + i]), colour, width_px,
                     cv2.LINE_AA, shift=4)
        cv2.line(img, tuple(px[-2]), tuple(px[-1]), colour, width_px, cv2.LINE_AA, shift=4)

    def _draw_ball(self, img: np.ndarray, centres: np.ndarray, colour: tuple[float, float, float],
                   k: np.ndarray, k_inv: np.ndarray) -> None:
        """Composite one ball, averaged over its positions during the exposure.

        Coverage is the fraction of each pixel's 4×4 sub-samples inside the outline conic;
        shading is Lambertian at the ray's hit point on the sphere (foam is matte)."""
        radius = self.ball_diameter_mm / 2
        height, width = img.shape[:2]
        conics = [_sphere_conic(c, radius, k_inv) for c in centres]
        boxes = np.array([_ellipse_box(q) for q in conics])
        u0 = max(0, int(math.floor(boxes[:, 0].min())))
        u1 = min(width, int(math.ceil(boxes[:, 1].max())) + 1)
        v0 = max(0, int(math.floor(boxes[:, 2].min())))
        v1 = min(height, int(math.ceil(boxes[:, 3].max())) + 1)
        if u1 <= u0 or v1 <= v0:
            return
        nw, nh, n = u1 - u0, v1 - v0, _SUPERSAMPLE
        us = (np.arange(u0 * n, u1 * n, dtype=np.float64) - (n - 1) / 2) / n
        vs = (np.arange(v0 * n, v1 * n, dtype=np.float64) - (n - 1) / 2) / n
        # normalised ray (x, y, 1) of each pixel centre; K has no skew in this scene
        x = ((np.arange(u0, u1) - k[0, 2]) / k[0, 0])[None, :]
        y = ((np.arange(v0, v1) - k[1, 2]) / k[1, 1])[:, None]
        inv_len = 1.0 / np.sqrt(x * x + y * y + 1.0)
        ray_light = (x * _LIGHT_DIR_CAM[0] + y * _LIGHT_DIR_CAM[1] + _LIGHT_DIR_CAM[2]) * inv_len
        cover_sum = np.zeros((nh, nw), np.float32)
        shade_sum = np.zeros((nh, nw), np.float32)
        for q, c in zip(conics, centres):
            row = (q[0, 0] * us + 2 * q[0, 2]) * us
            col = (q[1, 1] * vs + 2 * q[1, 2]) * vs + q[2, 2]
            f = np.multiply.outer(2 * q[0, 1] * vs, us)
            f += row[None, :]
            f += col[:, None]
            cover = cv2.resize((f < 0).astype(np.float32), (nw, nh), interpolation=cv2.INTER_AREA)
            b = (x * c[0] + y * c[1] + c[2]) * inv_len
            hit = b - np.sqrt(np.maximum(b * b - (c @ c - radius * radius), 0.0))
            diffuse = np.maximum((hit * ray_light - c @ _LIGHT_DIR_CAM) / radius, 0.0)
            cover_sum += cover
            shade_sum += cover * (0.35 + 0.65 * diffuse)
        m = float(len(conics))
        roi = img[v0:v1, u0:u1]
        cover = (cover_sum / m)[..., None]
        out = (shade_sum / m)[..., None] * np.asarray(colour, np.float32) + (1.0 - cover) * roi
        roi[...] = np.clip(out + 0.5, 0, 255).astype(np.uint8)

    def _add_noise(self, img: np.ndarray, t_s: float) -> None:
        """Seeded sensor noise: a window of a pre-drawn field, its offset drawn from (seed, t)."""
        height, width = img.shape[:2]
        key = ("noise", width, height)
        if key not in self._cache:
            rng = np.random.default_rng([self.seed, width, height, 1])
            field = np.rint(rng.normal(0.0, self.noise_sigma,
                                       (height + _NOISE_PAD, width + _NOISE_PAD, 3)))
            self._cache[key] = np.clip(field, 0, 255).astype(np.uint8)
            self._cache[("noise-", width, height)] = np.clip(-field, 0, 255).astype(np.uint8)
        pos, neg = self._cache[key], self._cache[("noise-", width, height)]
        frame_key = int(round(t_s * 1e6)) % (2**62)
        oy, ox, oy2, ox2 = np.random.default_rng([self.seed, frame_key]).integers(0, _NOISE_PAD, 4)
        cv2.add(img, pos[oy:oy + height, ox:ox + width], dst=img)
        cv2.subtract(img, neg[oy2:oy2 + height, ox2:ox2 + width], dst=img)

    def frame_truth(self, t_s: float) -> dict:
        """What a synthetic source attaches to `Frame.truth`: scene time and ball centres (mm)."""
        return {"t_scene_s": float(t_s),
                "points_mm": {k: [float(x) for x in v] for k, v in self.truth_points_mm(t_s).items()}}


def _fixed(p: np.ndarray) -> tuple[int, int]:
    """A point in the 4-bit fixed point that OpenCV's drawing functions take with shift=4."""
    return int(round(p[0] * 16)), int(round(p[1] * 16))


def _sphere_conic(c: np.ndarray, radius: float, k_inv: np.ndarray) -> np.ndarray:
    """Pixel conic of a sphere's outline: p̃ᵀ Q p̃ < 0 inside. Rays x inside the tangent cone
    satisfy (x·c)² > |x|² (|c|² − R²); in pixels x = K⁻¹ p̃."""
    m = np.outer(c, c) - (c @ c - radius * radius) * np.eye(3)
    return -(k_inv.T @ m @ k_inv)


def _ellipse_box(q: np.ndarray) -> tuple[float, float, float, float]:
    """Pixel bounding box (u_min, u_max, v_min, v_max) of the outline, with a 2 px margin."""
    uc, vc, a, _ = _ellipse(q)
    return uc - a - 2, uc + a + 2, vc - a - 2, vc + a + 2


def _ellipse(q: np.ndarray) -> tuple[float, float, float, float]:
    """Centre (u, v) and semi-axes (major, minor) of the ellipse p̃ᵀ Q p̃ = 0."""
    q2, q1 = q[:2, :2], q[:2, 2]
    centre = -np.linalg.solve(q2, q1)
    level = centre @ q2 @ centre - q[2, 2]
    lam = np.linalg.eigvalsh(q2)
    return float(centre[0]), float(centre[1]), float(math.sqrt(level / lam[0])), float(math.sqrt(level / lam[1]))
