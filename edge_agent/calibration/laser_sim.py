"""The simulation of the seed chapter (Hu & Chang's laser calibration, section 6.3.1).

Parameters are the chapter's: fu = fv = 550, alpha_c = 0, (u0, v0) = (320, 240), camera angles
(-90°, -10°, -170°) and centre [510, 151, 430] mm, laser angles (21.80°, 53.39°) and origin
[0, -10, 30] mm, planes a1 = [152.41, 138.34, -163.92] and a2 = [48.68, 31.47, -153.81] mm,
640×480 images. Single plane: 8 orientations × 10 samples; two planes: 4 orientations per plane
× 10 samples; 80 samples either way; Gaussian pixel noise; 100 independent trials per level.

The chapter does not say how the tool poses were drawn, so this is our choice, kept close to
its advice ("the end-effector is close to the workspace"): per orientation a spot target drawn
in the central part of the image, a beam direction within 40° of the plane normal, the pointer
100-250 mm from the plane, and three translation directions at least 30° from the beam,
heading towards the image centre, with steps of 50 mm (STEP_MM); any pose whose spot leaves
the image is drawn again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .laser import (I_EULER, I_FU, I_PLANES, I_T, PARAM_NAMES, LaserCalibrationError,
                    LaserSamples, calibrate, laser_direction, make_vector, perp_basis,
                    project, quat_to_matrix, rot_zyx)

IMAGE_SIZE = (640, 480)
#: The chapter's principal point, fixed for one plane; our image centre would be (319.5, 239.5)
#: because pixel (0, 0) is the centre of the top-left pixel (DESIGN §4).
SEED_PRINCIPAL_POINT = (320.0, 240.0)
SEED_PLANES_MM = ((152.41, 138.34, -163.92), (48.68, 31.47, -153.81))
N_SAMPLES = 80
ORIENTATIONS = {1: 8, 2: 4}  # per plane
POSITIONS_PER_DIRECTION = 3
STEP_MM = 50.0
BEAM_CONE_DEG = 40.0
STANDOFF_MM = (100.0, 250.0)
MIN_DIR_BEAM_DEG = 30.0
MARGIN_PX = 10.0


def seed_truth(n_planes: int = 2) -> np.ndarray:
    """The chapter's true parameter vector with its first `n_planes` planes."""
    return make_vector(
        fu=550.0, fv=550.0, alpha_c=0.0, u0=320.0, v0=240.0, dist=np.zeros(4),
        cam_euler_rad=np.radians([-90.0, -10.0, -170.0]), cam_t_mm=[510.0, 151.0, 430.0],
        laser_theta_rad=math.radians(21.80), laser_phi_rad=math.radians(53.39),
        laser_o_mm=[0.0, -10.0, 30.0], planes_a_mm=SEED_PLANES_MM[:n_planes])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        return _axis_angle(perp_basis(a)[0], math.pi)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation (normalised Gaussian quaternion)."""
    return quat_to_matrix(rng.normal(size=4))


def _backproject_to_plane(x: np.ndarray, uv: np.ndarray, a: np.ndarray) -> np.ndarray | None:
    """The plane point seen at pixel uv by the (distortion-free) camera of x."""
    K = np.array([[x[0], x[0] * x[2], x[3]], [0, x[1], x[4]], [0, 0, 1.0]])
    R_BC = rot_zyx(*x[I_EULER])
    t = x[I_T]
    ray = R_BC @ np.linalg.solve(K, [uv[0], uv[1], 1.0])
    s = (a @ a - a @ t) / (a @ ray)
    return t + s * ray if s > 0 else None


@dataclass(frozen=True)
class PoseDesign:
    """How the simulated operator moves the tool (the chapter leaves this open)."""

    step_mm: float = STEP_MM
    beam_cone_deg: float = BEAM_CONE_DEG
    standoff_mm: tuple[float, float] = STANDOFF_MM
    min_dir_beam_deg: float = MIN_DIR_BEAM_DEG
    target_region: float = 0.95  # fraction of the image (centred) where start spots are drawn
    margin_px: float = MARGIN_PX


def generate_samples(truth: np.ndarray, n_planes: int, orientations_per_plane: int,
                     rng: np.random.Generator, noise_px: float = 0.0,
                     image_size: tuple[int, int] = IMAGE_SIZE,
                     design: PoseDesign = PoseDesign()) -> tuple[LaserSamples, np.ndarray]:
    """Protocol samples (start + 3 directions × 3 positions per orientation) and the true
    noise-free pixels. Candidates are drawn in batches and the first whose ten spots all
    land inside the image (in front of camera and pointer) is kept."""
    R_all, p_all, plane_all, group_all = [], [], [], []
    for k, R, P in protocol_poses(truth, n_planes, orientations_per_plane, rng, image_size,
                                  design):
        R_all.append(np.repeat(R[None], len(P), axis=0))
        p_all.append(P)
        plane_all += [k] * len(P)
        group_all += [len(R_all) - 1] * len(P)
    R_BE = np.concatenate(R_all)
    p_BE = np.concatenate(p_all)
    plane = np.asarray(plane_all)
    uv_true, _, _ = project(truth, R_BE, p_BE, plane, n_planes)
    uv = uv_true + rng.normal(scale=noise_px, size=uv_true.shape) if noise_px > 0 else uv_true
    return LaserSamples(R_BE, p_BE, uv, plane, np.asarray(group_all)), uv_true


def protocol_poses(truth: np.ndarray, n_planes: int, orientations_per_plane: int,
                   rng: np.random.Generator, image_size: tuple[int, int] = IMAGE_SIZE,
                   design: PoseDesign = PoseDesign()) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per orientation, in protocol order: (plane index, R_BE, the 10 tool positions p_BE)."""
    d_E = laser_direction(truth[15], truth[16])
    o_E = np.array([0.0, truth[17], truth[18]])
    planes = truth[I_PLANES:I_PLANES + 3 * n_planes].reshape(n_planes, 3)
    return [(k, *_draw_orientation(truth, planes[k], k, n_planes, d_E, o_E, rng, image_size,
                                   design))
            for k in range(n_planes) for _ in range(orientations_per_plane)]


def _draw_orientation(truth: np.ndarray, a: np.ndarray, k: int, n_planes: int, d_E: np.ndarray,
                      o_E: np.ndarray, rng: np.random.Generator, image_size: tuple[int, int],
                      design: PoseDesign, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    w, h = image_size
    n = a / np.linalg.norm(a)
    if n @ (truth[I_T] - a) < 0:
        n = -n  # normal towards the camera side, where the pointer is
    lo = 0.5 * (1 - design.target_region)
    steps = np.array([m * design.step_mm for m in range(1, POSITIONS_PER_DIRECTION + 1)])
    cos_dir = math.cos(math.radians(design.min_dir_beam_deg))
    for _ in range(1000):
        for _ in range(batch):
            target = rng.uniform([lo * w, lo * h], [(1 - lo) * w, (1 - lo) * h])
            X = _backproject_to_plane(truth, target, a)
            if X is None:
                continue
            d_B = _cone_direction(-n, design.beam_cone_deg, rng)
            dirs = _random_rotation(rng)
            if np.any(np.abs(dirs.T @ d_B) > cos_dir):
                continue
            R = _axis_angle(d_B, rng.uniform(-math.pi, math.pi)) @ _rotation_between(d_E, d_B)
            p0 = X - rng.uniform(*design.standoff_mm) * d_B - R @ o_E
            # Translate towards the middle of the image, as an operator watching it would.
            towards = _backproject_to_plane(truth, np.array([w / 2, h / 2]), a) - X
            dirs = dirs * np.where(dirs.T @ towards < 0, -1.0, 1.0)[None, :]
            P = np.vstack([p0[None], (p0 + steps[None, :, None] * dirs.T[:, None, :]).reshape(-1, 3)])
            uv, z, lam = project(truth, np.repeat(R[None], len(P), axis=0), P,
                                 np.full(len(P), k), n_planes)
            m = design.margin_px
            if (np.all(uv > m) and np.all(uv[:, 0] < w - 1 - m) and np.all(uv[:, 1] < h - 1 - m)
                    and np.all(z > 0) and np.all(lam > 0)):
                return R, P
    raise RuntimeError("could not place an orientation inside the image")


def _cone_direction(axis: np.ndarray, half_angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A direction uniformly distributed over the spherical cap around `axis`."""
    cos_max = math.cos(math.radians(half_angle_deg))
    c = rng.uniform(cos_max, 1.0)
    s = math.sqrt(1 - c * c)
    phi = rng.uniform(0, 2 * math.pi)
    e1, e2 = perp_basis(axis)
    return c * axis + s * (math.cos(phi) * e1 + math.sin(phi) * e2)


def relative_errors(x: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """The chapter's error measures, in percent: fu, rotation and translation (Frobenius
    norms of the differences relative to the true ones) and the first plane vector."""
    R_t, R_e = rot_zyx(*truth[I_EULER]), rot_zyx(*x[I_EULER])
    return {
        "fu": 100 * abs(x[I_FU] - truth[I_FU]) / truth[I_FU],
        "rot": 100 * np.linalg.norm(R_e - R_t) / np.linalg.norm(R_t),
        "trans": 100 * np.linalg.norm(x[I_T] - truth[I_T]) / np.linalg.norm(truth[I_T]),
        "plane1": 100 * np.linalg.norm(x[I_PLANES:I_PLANES + 3] - truth[I_PLANES:I_PLANES + 3])
        / np.linalg.norm(truth[I_PLANES:I_PLANES + 3]),
    }


@dataclass
class TrialStats:
    n_planes: int
    noise_px: float
    trials: int
    closed_form: dict[str, float]  # mean relative errors, %
    refined: dict[str, float]
    fu_rmse: float  # px, refined
    fu_sigma_rms: float  # px, RMS of the reported sigma of fu
    #: per free parameter: RMS error of the refined value over the RMS of its sigma
    sigma_ratio: dict[str, float]
    failures: int
    mean_time_s: float
    max_time_s: float

    def as_dict(self) -> dict[str, Any]:
        return {"planes": self.n_planes, "noise_px": self.noise_px, "trials": self.trials,
                "closed_form_pct": self.closed_form, "refined_pct": self.refined,
                "fu_rmse_px": self.fu_rmse, "fu_sigma_rms_px": self.fu_sigma_rms,
                "sigma_ratio": self.sigma_ratio, "failures": self.failures,
                "mean_time_s": self.mean_time_s, "max_time_s": self.max_time_s}


def run_trials(n_planes: int, noise_px: float, trials: int, seed: int = 0) -> TrialStats:
    """`trials` independent simulations (new poses, new noise) and calibrations."""
    truth = seed_truth(n_planes)
    rng = np.random.default_rng([seed, n_planes, int(round(noise_px * 1000))])
    cf, rf, errors, sig, times = [], [], [], [], []
    failures = 0
    angles = [9, 10, 11, 15, 16]
    for _ in range(trials):
        samples, _ = generate_samples(truth, n_planes, ORIENTATIONS[n_planes], rng, noise_px)
        try:
            res = calibrate(samples, IMAGE_SIZE, principal_point=SEED_PRINCIPAL_POINT
                            if n_planes == 1 else None)
        except LaserCalibrationError:
            failures += 1
            continue
        cf.append(relative_errors(res.initial, truth))
        rf.append(relative_errors(res.refined, truth))
        err = res.refined - truth
        err[angles] = np.arctan2(np.sin(err[angles]), np.cos(err[angles]))
        errors.append(err)
        sig.append(res.sigma_x)
        free = res.free
        times.append(res.elapsed_s)

    def mean(rows: list[dict[str, float]]) -> dict[str, float]:
        return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}

    rmse = np.sqrt(np.mean(np.square(errors), axis=0)) if errors else np.full(len(truth), np.nan)
    sig_rms = np.sqrt(np.mean(np.square(sig), axis=0)) if sig else np.full(len(truth), np.nan)
    names = list(PARAM_NAMES) + [f"a{k + 1}_{c}" for k in range(n_planes) for c in "xyz"]
    ratio = {names[i]: float(rmse[i] / sig_rms[i]) for i in range(len(truth))
             if errors and free[i] and noise_px > 0 and sig_rms[i] > 0}
    return TrialStats(
        n_planes=n_planes, noise_px=noise_px, trials=trials, closed_form=mean(cf),
        refined=mean(rf), fu_rmse=float(rmse[I_FU]), fu_sigma_rms=float(sig_rms[I_FU]),
        sigma_ratio=ratio, failures=failures,
        mean_time_s=float(np.mean(times)) if times else math.nan,
        max_time_s=float(np.max(times)) if times else math.nan)


def format_table(stats: list[TrialStats]) -> str:
    """The chapter's Figure 6-7 as a table: mean relative errors (%) per noise level."""
    head = (f"{'planes':>6} {'noise px':>8} | {'closed form: fu':>15} {'rot':>7} {'trans':>7} | "
            f"{'refined: fu':>11} {'rot':>7} {'trans':>7} | {'fu sd/σ':>7} {'fail':>4}")
    lines = [head, "-" * len(head)]
    for s in stats:
        c, r = s.closed_form, s.refined
        ratio = s.fu_rmse / s.fu_sigma_rms if s.noise_px > 0 and s.fu_sigma_rms > 0 else math.nan
        lines.append(
            f"{s.n_planes:>6} {s.noise_px:>8.2f} | {c.get('fu', math.nan):>15.3f} "
            f"{c.get('rot', math.nan):>7.3f} {c.get('trans', math.nan):>7.3f} | "
            f"{r.get('fu', math.nan):>11.3f} {r.get('rot', math.nan):>7.3f} "
            f"{r.get('trans', math.nan):>7.3f} | "
            + (f"{ratio:>7.2f}" if math.isfinite(ratio) else f"{'-':>7}") + f" {s.failures:>4}")
    return "\n".join(lines)
