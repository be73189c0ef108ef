"""Laser-pointer hand-eye-workspace and camera calibration (DESIGN §10, after Hu & Chang 2014).

A fixed camera watches the spot that a laser pointer on a tracked tool makes on one or more
planes. Conventions (contract, DESIGN §10):

- tool pose per sample: ``X_B = R_BE X_E + p_BE`` (mm);
- camera: ``R_BC = Rz(theta) Ry(phi) Rx(psi)``, centre ``t_BC`` in B, ``X_C = R_BC^T (X_B - t_BC)``;
- laser in E: direction ``[sin φ cos θ, sin φ sin θ, cos φ]``, origin ``o_E`` with ``o_E[0] = 0``;
- plane k: ``{X : a_k·X = |a_k|²}`` in B;
- Bouguet distortion, ``u = fu (xd + alpha_c yd) + u0``, ``v = fv yd + v0``.

The closed form uses the pure-translation protocol. With the orientation fixed, translating
the tool by Δ moves the laser line rigidly, so the spot moves by an affine map of Δ (projection
onto the plane along the beam) followed by the plane-to-image homography: per orientation group
the image is a 3×4 projective map of the tool position whose right null vector is the beam
direction (the translation that leaves the spot fixed). From the beam direction and the
inverse maps of two orientations on one plane the laser origin follows linearly (two laser lines
that light the same image point must meet), then every spot is triangulated in B, the plane is
fitted, and the camera comes from a DLT (several planes) or from the plane homography with a
fixed principal point (one plane). Every step is exact on noise-free data. Levenberg-Marquardt
then refines all parameters on the reprojection error.

Angles are radians inside; the result dictionaries carry degrees where the key says ``_deg``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from ..textfile import NotUtf8, decode

# Layout of the full parameter vector.
I_FU, I_FV, I_AC, I_U0, I_V0 = 0, 1, 2, 3, 4
I_DIST = slice(5, 9)  # k1, k2, p1, p2
I_TANGENTIAL = slice(7, 9)  # p1, p2
I_EULER = slice(9, 12)  # theta, phi, psi of R_BC
I_T = slice(12, 15)  # t_BC
I_LTH, I_LPH, I_OY, I_OZ = 15, 16, 17, 18
I_PLANES = 19
N_BASE = 19
PARAM_NAMES = ("fu", "fv", "alpha_c", "u0", "v0", "k1", "k2", "p1", "p2",
               "cam_theta", "cam_phi", "cam_psi", "cam_tx", "cam_ty", "cam_tz",
               "laser_theta", "laser_phi", "laser_oy", "laser_oz")

DISTORTION_MODES = ("none", "radial", "full")
MIN_GROUP_SAMPLES = 6  # a 3×4 projective map has 11 degrees of freedom
# Below this ratio of the spots' spread off their best common plane to their smallest spread
# within it, the DLT barely sees depth: the principal point's uncertainty grows as the ratio
# shrinks, until one plane with the principal point fixed is the better answer (docs).
MIN_DEPTH_RATIO = 0.05
#: Spots on one plane are triangulated from two orientation groups' beams: beams closer than
#: this (the tool only turned about the beam, or not at all) meet nowhere in particular.
MIN_BEAM_ANGLE_DEG = 2.0


class LaserCalibrationError(ValueError):
    """The samples cannot support a calibration; the message says why and is shown as is."""


# -- samples ------------------------------------------------------------------------------------


@dataclass
class LaserSamples:
    """Observations: tool pose, spot pixel, plane index and orientation group per sample.

    Planes are indexed 0, 1, ... inside; ``plane_labels[k]`` is what the user called plane k
    (the samples CSV's label), so messages and results name the plane the user knows.
    """

    R_BE: np.ndarray  # (N, 3, 3)
    p_BE_mm: np.ndarray  # (N, 3)
    uv_px: np.ndarray  # (N, 2)
    plane: np.ndarray  # (N,) int, 0-based, consecutive
    group: np.ndarray  # (N,) int, 0-based; unique across planes
    sample_ids: list[str] = field(default_factory=list)
    plane_labels: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.R_BE = np.asarray(self.R_BE, dtype=float).reshape(-1, 3, 3)
        self.p_BE_mm = np.asarray(self.p_BE_mm, dtype=float).reshape(-1, 3)
        self.uv_px = np.asarray(self.uv_px, dtype=float).reshape(-1, 2)
        self.plane = np.asarray(self.plane, dtype=int).ravel()
        self.group = np.asarray(self.group, dtype=int).ravel()
        n = len(self.uv_px)
        if not (len(self.R_BE) == len(self.p_BE_mm) == len(self.plane) == len(self.group) == n):
            raise LaserCalibrationError("samples: arrays of different lengths")
        if not self.sample_ids:
            self.sample_ids = [str(i) for i in range(n)]
        if not self.plane_labels:
            self.plane_labels = list(range(1, self.n_planes + 1))
        if len(self.plane_labels) != self.n_planes:
            raise LaserCalibrationError("samples: one plane label per plane needed")

    def __len__(self) -> int:
        return len(self.uv_px)

    @property
    def n_planes(self) -> int:
        return int(self.plane.max()) + 1 if len(self) else 0


# -- rotations ----------------------------------------------------------------------------------


def rot_zyx(theta: Any, phi: Any, psi: Any) -> np.ndarray:
    """R = Rz(theta) Ry(phi) Rx(psi), shape (..., 3, 3) for array angles; complex-safe so
    Jacobians can use complex steps."""
    ct, st, cp, sp, cs, ss = (np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi),
                              np.cos(psi), np.sin(psi))
    return np.stack([
        np.stack([ct * cp, ct * sp * ss - st * cs, ct * sp * cs + st * ss], axis=-1),
        np.stack([st * cp, st * sp * ss + ct * cs, st * sp * cs - ct * ss], axis=-1),
        np.stack([-sp, cp * ss, cp * cs], axis=-1),
    ], axis=-2)


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """(theta, phi, psi) of R = Rz(theta) Ry(phi) Rx(psi), phi in [-pi/2, pi/2]."""
    theta = math.atan2(R[1, 0], R[0, 0])
    phi = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    psi = math.atan2(R[2, 1], R[2, 2])
    return np.array([theta, phi, psi])


def laser_direction(theta: Any, phi: Any) -> np.ndarray:
    return np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)],
                    axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=float)
    m = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(m)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def perp_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors e1, e2 = n × e1 completing unit vector n to a right-handed basis."""
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))


# -- the model ----------------------------------------------------------------------------------


def n_params(n_planes: int) -> int:
    return N_BASE + 3 * n_planes


def spot_points(x: np.ndarray, R_BE: np.ndarray, p_BE: np.ndarray, plane: np.ndarray,
                n_planes: int) -> tuple[np.ndarray, np.ndarray]:
    """Spot positions in B (..., N, 3) and their distance along the beam (lambda, (..., N))
    for parameter vectors x of shape (..., n)."""
    o_E = np.stack([np.zeros_like(x[..., I_OY]), x[..., I_OY], x[..., I_OZ]], axis=-1)
    d_E = laser_direction(x[..., I_LTH], x[..., I_LPH])
    q = np.einsum("nij,...j->...ni", R_BE, o_E) + p_BE
    d = np.einsum("nij,...j->...ni", R_BE, d_E)
    planes = x[..., I_PLANES:I_PLANES + 3 * n_planes].reshape(x.shape[:-1] + (n_planes, 3))
    a = planes[..., plane, :]
    lam = (np.sum(a * a, axis=-1) - np.sum(a * q, axis=-1)) / np.sum(a * d, axis=-1)
    return q + lam[..., None] * d, lam


def project(x: np.ndarray, R_BE: np.ndarray, p_BE: np.ndarray, plane: np.ndarray,
            n_planes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted pixels (..., N, 2), camera depths z_C and beam distances lambda (..., N)."""
    X, lam = spot_points(x, R_BE, p_BE, plane, n_planes)
    R_BC = rot_zyx(x[..., 9], x[..., 10], x[..., 11])
    Xc = np.einsum("...ni,...ij->...nj", X - x[..., None, I_T], R_BC)  # R_BC^T (X - t_BC)
    xn, yn = Xc[..., 0] / Xc[..., 2], Xc[..., 1] / Xc[..., 2]

    def c(i: int) -> np.ndarray:
        return x[..., i, None]

    r2 = xn * xn + yn * yn
    radial = 1 + c(5) * r2 + c(6) * r2 * r2
    xd = xn * radial + 2 * c(7) * xn * yn + c(8) * (r2 + 2 * xn * xn)
    yd = yn * radial + c(7) * (r2 + 2 * yn * yn) + 2 * c(8) * xn * yn
    u = c(I_FU) * (xd + c(I_AC) * yd) + c(I_U0)
    v = c(I_FV) * yd + c(I_V0)
    return np.stack([u, v], axis=-1), Xc[..., 2], lam


def _complex_step_jacobian(fun, x: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Jacobian of fun at x over the free indices, exact to rounding (complex step). `fun`
    takes a batch of parameter vectors (B, n) and returns (B, m)."""
    h = 1e-30
    idx = np.flatnonzero(free)
    batch = np.repeat(x.astype(complex)[None], len(idx), axis=0)
    batch[np.arange(len(idx)), idx] += 1j * h
    return np.imag(fun(batch)).T / h


# -- the parameter set as the result JSON shows it ---------------------------------------------


def params_dict(x: np.ndarray, n_planes: int) -> dict[str, Any]:
    """The P object of DESIGN §10 for parameter vector x."""
    flat = _derived(np.asarray(x, dtype=float), n_planes)
    return _unflatten(flat, n_planes)


def _derived(x: np.ndarray, n_planes: int) -> np.ndarray:
    """Every reported number as one flat vector (..., m); complex-safe for sigma propagation."""
    R_BC = rot_zyx(x[..., 9], x[..., 10], x[..., 11])
    d_E = laser_direction(x[..., I_LTH], x[..., I_LPH])
    deg = 180.0 / math.pi
    o_E = np.stack([np.zeros_like(x[..., I_OY]), x[..., I_OY], x[..., I_OZ]], axis=-1)
    return np.concatenate([
        x[..., 0:9], R_BC.reshape(x.shape[:-1] + (9,)), x[..., 9:12] * deg, x[..., 12:15], d_E,
        o_E, x[..., I_LTH:I_LPH + 1] * deg, x[..., I_PLANES:I_PLANES + 3 * n_planes],
    ], axis=-1)


def _unflatten(f: np.ndarray, n_planes: int) -> dict[str, Any]:
    f = [float(v) for v in np.real(f)]
    return {
        "fu": f[0], "fv": f[1], "alpha_c": f[2], "u0": f[3], "v0": f[4],
        "dist": f[I_DIST],  # the flat vector starts with x[0:9]
        "R_BC": [f[9:12], f[12:15], f[15:18]],
        "cam_euler_deg": f[18:21],
        "cam_t_mm": f[21:24],
        "laser_dir_E": f[24:27],
        "laser_o_mm": f[27:30],
        "laser_angles_deg": f[30:32],
        "planes_a_mm": [f[32 + 3 * k:35 + 3 * k] for k in range(n_planes)],
    }


def make_vector(*, fu: float, fv: float, alpha_c: float, u0: float, v0: float,
                dist: np.ndarray | list[float], cam_euler_rad: np.ndarray | list[float],
                cam_t_mm: np.ndarray | list[float], laser_theta_rad: float,
                laser_phi_rad: float, laser_o_mm: np.ndarray | list[float],
                planes_a_mm: np.ndarray | list[list[float]]) -> np.ndarray:
    planes = np.asarray(planes_a_mm, dtype=float).reshape(-1, 3)
    o = np.asarray(laser_o_mm, dtype=float)
    if abs(o[0]) > 1e-12:
        raise ValueError("laser_o_mm[0] must be 0 (DESIGN §10 convention)")
    x = np.zeros(n_params(len(planes)))
    x[0:5] = [fu, fv, alpha_c, u0, v0]
    x[I_DIST] = dist
    x[9:12] = cam_euler_rad
    x[12:15] = cam_t_mm
    x[I_LTH], x[I_LPH] = laser_theta_rad, laser_phi_rad
    x[I_OY], x[I_OZ] = o[1], o[2]
    x[I_PLANES:] = planes.ravel()
    return x


# -- closed form --------------------------------------------------------------------------------


def _normalizer(pts: np.ndarray, what: str) -> tuple[np.ndarray, float]:
    """Hartley normalisation: centroid and the scale that makes the mean distance sqrt(dim).
    `what` names the points for the error when they all coincide."""
    c = pts.mean(axis=0)
    s = float(np.mean(np.linalg.norm(pts - c, axis=1)))
    if s <= 0:
        raise LaserCalibrationError(f"{what} all coincide")
    return c, float(np.sqrt(pts.shape[1]) / s)


@dataclass
class _GroupMap:
    """The maps tool position -> spot pixel of one orientation group, in normalised units.

    ``M`` is the general 3×4 projective map (DLT), used only to find the beam direction; once
    the beam direction d is known the spot depends on the position only through its part
    orthogonal to d, and ``G`` is the 2D homography from that part to the pixel.
    """

    plane: int
    idx: np.ndarray
    R: np.ndarray  # mean tool rotation of the group
    M: np.ndarray  # 3×4
    p_c: np.ndarray
    p_s: float
    u_c: np.ndarray
    u_s: float
    ref: np.ndarray = field(default_factory=lambda: np.zeros(3))
    basis: np.ndarray = field(default_factory=lambda: np.zeros((3, 2)))
    G: np.ndarray = field(default_factory=lambda: np.eye(3))

    def line_through(self, uv: np.ndarray) -> np.ndarray:
        """For each pixel, a tool position of this orientation that puts the spot there (the
        beam-direction component is that of the group centroid)."""
        un = np.column_stack([(uv - self.u_c) * self.u_s, np.ones(len(uv))])
        s = np.linalg.solve(self.G, un.T).T
        return self.p_c + (s[:, :2] / s[:, 2:3]) @ self.basis.T / self.p_s


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (np.cross costs more than the arithmetic on small arrays)."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _fit_group_map(samples: LaserSamples, idx: np.ndarray, plane: int) -> _GroupMap:
    P, U = samples.p_BE_mm[idx], samples.uv_px[idx]
    R = nearest_rotation(samples.R_BE[idx].mean(axis=0))
    where = f"orientation group of sample {samples.sample_ids[idx[0]]}"
    p_c, p_s = _normalizer(P, f"{where}: the tool positions")
    u_c, u_s = _normalizer(U, f"{where}: the spots")
    A = _dlt_rows((P - p_c) * p_s, (U - u_c) * u_s)
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s[-2] < 1e-9 * s[0]:
        raise LaserCalibrationError(
            f"{where}: the translations do not determine the spot motion (need translations "
            "along three independent directions, none along the beam)")
    return _GroupMap(plane, idx, R, Vt[-1].reshape(3, 4), p_c, p_s, u_c, u_s)


def _check_beam_angles(samples: LaserSamples, groups: list[_GroupMap], d_E: np.ndarray) -> None:
    """Each plane needs two groups whose beams cross it at an angle to each other."""
    for k, label in enumerate(samples.plane_labels):
        beams = [g.R @ d_E for g in groups if g.plane == k]
        widest = max((math.degrees(math.acos(min(1.0, abs(float(a @ b)))))
                      for i, a in enumerate(beams) for b in beams[i + 1:]))
        if widest < MIN_BEAM_ANGLE_DEG:
            raise LaserCalibrationError(
                f"plane {label}: its orientation groups point the beam the same way (widest "
                f"angle {widest:.1f}°, need {MIN_BEAM_ANGLE_DEG:g}°), so its spots cannot be "
                "triangulated; tilt the tool differently for each orientation group")


def closed_form(samples: LaserSamples, image_size: tuple[int, int],
                principal_point: tuple[float, float] | None = None) -> np.ndarray:
    """Initial parameters, exact on noise-free data (distortion zero).

    With one plane the principal point (image centre unless given) and zero skew are assumed,
    since a single plane only identifies the focal lengths.
    """
    n_planes = samples.n_planes
    groups = _group_maps(samples)

    # Beam direction in E: each group's map annihilates R_g d_E.
    stack = []
    for g in groups:
        B = g.M[:, :3] @ g.R
        stack.append(B / np.linalg.norm(B))
    d_E = np.linalg.svd(np.vstack(stack))[2][-1]
    if abs(d_E[0]) < 1e-9:
        raise LaserCalibrationError("the laser beam is perpendicular to the tool x axis; the "
                                    "origin convention o_E[0] = 0 cannot be used")

    d_E = _refine_beam(samples, groups, d_E)
    _check_beam_angles(samples, groups, d_E)

    # Laser origin: lines of two orientations that light the same pixel meet. Each equation
    # is weighted by the sine of the angle between the two beams and by how far the pixel
    # lies outside the spots that fitted the other group's homography (extrapolating a
    # homography amplifies its noise).
    rows, rhs = [], []
    for g in groups:
        for h in groups:
            if h is g or h.plane != g.plane:
                continue
            d_h = h.R @ d_E
            uv = samples.uv_px[g.idx]
            p0 = h.line_through(uv)
            wt = _interpolation_weight(uv, samples.uv_px[h.idx])
            R_i = samples.R_BE[g.idx]
            m = _cross(R_i @ d_E, d_h) * wt[:, None]
            dR = h.R[None] - R_i
            rows.append(np.einsum("ni,nij->nj", m, dR[:, :, 1:]))
            rhs.append(np.sum(m * (samples.p_BE_mm[g.idx] - p0), axis=1))
    rows_a = np.vstack(rows)
    if np.linalg.svd(rows_a, compute_uv=False)[-1] < 1e-6 * max(1.0, np.abs(rows_a).max()):
        raise LaserCalibrationError("the tool orientations are too similar to locate the laser "
                                    "origin; rotate the tool more between orientation groups")
    oy, oz = _robust_lstsq(rows_a, np.concatenate(rhs))
    o_E = np.array([0.0, oy, oz])

    # Triangulate spots, fit each plane, intersect every sample's own beam with its plane.
    q = np.einsum("nij,j->ni", samples.R_BE, o_E) + samples.p_BE_mm
    d = np.einsum("nij,j->ni", samples.R_BE, d_E)
    planes = np.zeros((n_planes, 3))
    X = np.zeros((len(samples), 3))
    lam = np.zeros(len(samples))
    for k in range(n_planes):
        tri, conf = [], []
        for g in (g for g in groups if g.plane == k):
            acc = np.zeros((len(g.idx), 3))
            wsum = np.zeros(len(g.idx))
            for h in (h for h in groups if h.plane == k and h is not g):
                d_h = h.R @ d_E
                uv = samples.uv_px[g.idx]
                p0 = h.line_through(uv) + h.R @ o_E
                # inverse-variance weight: the midpoint error along the beam grows as
                # 1/sin(angle between the beams) and with homography extrapolation
                wt = (_interpolation_weight(uv, samples.uv_px[h.idx])
                      * np.linalg.norm(_cross(d[g.idx], d_h), axis=1)) ** 2
                acc += wt[:, None] * _closest_points(q[g.idx], d[g.idx], p0,
                                                     np.broadcast_to(d_h, p0.shape))
                wsum += wt
            tri.append(acc / wsum[:, None])
            conf.append(wsum)
        label = samples.plane_labels[k]
        n, dist = _fit_plane(np.vstack(tri), np.concatenate(conf), label)
        if abs(dist) < 1e-6:
            raise LaserCalibrationError(f"plane {label} passes through the tool base origin; "
                                        "the plane vector a_k is undefined there")
        planes[k] = dist * n
        sel = samples.plane == k
        lam[sel] = (dist - q[sel] @ n) / (d[sel] @ n)
        X[sel] = q[sel] + lam[sel, None] * d[sel]
    if np.median(lam) < 0:  # the spot lies ahead of the pointer: pick that beam sense
        d_E = -d_E
    theta_l = math.atan2(d_E[1], d_E[0])
    phi_l = math.acos(max(-1.0, min(1.0, d_E[2])))

    w, h_img = image_size
    if n_planes >= 2:
        _check_depth(X, samples.plane_labels)
        K, R_BC, t_BC = _camera_from_points(X, samples.uv_px)
    else:
        pp = principal_point or ((w - 1) / 2.0, (h_img - 1) / 2.0)
        K, R_BC, t_BC = _camera_from_plane(X, samples.uv_px, planes[0], pp, image_size)
    return make_vector(
        fu=K[0, 0], fv=K[1, 1], alpha_c=K[0, 1] / K[0, 0], u0=K[0, 2], v0=K[1, 2],
        dist=np.zeros(4), cam_euler_rad=euler_zyx(R_BC), cam_t_mm=t_BC,
        laser_theta_rad=theta_l, laser_phi_rad=phi_l, laser_o_mm=o_E, planes_a_mm=planes)


def _fit_homographies(groups: list[_GroupMap], data: list[tuple[np.ndarray, np.ndarray]],
                      d_E: np.ndarray) -> np.ndarray:
    """Fit every group's G for beam direction d_E (one batched SVD); pixel residuals."""
    n_max = max(len(P) for P, _ in data)
    A = np.zeros((len(groups), 2 * n_max, 9))
    srcs, dsts = [], []
    for k, (g, (P, U)) in enumerate(zip(groups, data)):
        d = g.R @ d_E
        e1 = _cross(d, g.ref)
        e1 /= np.linalg.norm(e1)
        g.basis = np.column_stack([e1, _cross(d, e1)])
        src = (P - g.p_c) @ g.basis * g.p_s
        dst = (U - g.u_c) * g.u_s
        A[k, :2 * len(P)] = _dlt_rows(src, dst)
        srcs.append(src)
        dsts.append(dst)
    Vt = np.linalg.svd(A, full_matrices=False)[2]
    out = []
    for k, g in enumerate(groups):
        g.G = Vt[k, -1].reshape(3, 3)
        proj = np.column_stack([srcs[k], np.ones(len(srcs[k]))]) @ g.G.T
        out.append(((proj[:, :2] / proj[:, 2:3] - dsts[k]) / g.u_s).ravel())
    return np.concatenate(out)


def _least_squares(*args, **kwargs):
    """scipy's least_squares, imported on first use: scipy.optimize takes about half a second
    to import, which every CLI command would pay (the calibrate commands register at start)."""
    from scipy.optimize import least_squares

    return least_squares(*args, **kwargs)


def _refine_beam(samples: LaserSamples, groups: list[_GroupMap], d0: np.ndarray) -> np.ndarray:
    """The beam direction that makes every group's spots a 2D homography of the tool
    positions projected along the beam (two parameters in the tangent plane of d0)."""
    e1, e2 = perp_basis(d0)
    for g in groups:
        g.ref = np.eye(3)[np.argmin(np.abs(g.R @ d0))]
    data = [(samples.p_BE_mm[g.idx], samples.uv_px[g.idx]) for g in groups]

    def direction(z: np.ndarray) -> np.ndarray:
        d = d0 + z[0] * e1 + z[1] * e2
        return d / np.linalg.norm(d)

    sol = _least_squares(lambda z: _fit_homographies(groups, data, direction(z)), np.zeros(2),
                         method="lm", x_scale=1e-2, xtol=1e-10, ftol=1e-10)
    d = direction(sol.x)
    _fit_homographies(groups, data, d)  # leave every group's homography fitted at d
    return d


def _group_maps(samples: LaserSamples) -> list[_GroupMap]:
    out = []
    for gid in np.unique(samples.group):
        idx = np.flatnonzero(samples.group == gid)
        planes = np.unique(samples.plane[idx])
        if len(planes) != 1:
            raise LaserCalibrationError(
                f"orientation group of sample {samples.sample_ids[idx[0]]} spans several planes")
        if len(idx) < MIN_GROUP_SAMPLES:
            raise LaserCalibrationError(
                f"orientation group of sample {samples.sample_ids[idx[0]]} has {len(idx)} "
                f"samples; the closed form needs at least {MIN_GROUP_SAMPLES} (protocol: 10)")
        out.append(_fit_group_map(samples, idx, int(planes[0])))
    for k in range(samples.n_planes):
        if sum(g.plane == k for g in out) < 2:
            raise LaserCalibrationError(
                f"plane {samples.plane_labels[k]} has fewer than two orientation groups; each "
                "plane needs at least two tool orientations")
    return out


def _robust_lstsq(A: np.ndarray, b: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Least squares reweighted with Cauchy weights (scale from the median residual): a few
    equations through a badly extrapolated homography must not drag the solution. Exact data
    has zero residuals and keeps the plain solution."""
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    for _ in range(iterations):
        r = A @ x - b
        scale = 1.4826 * float(np.median(np.abs(r)))
        if scale <= 1e-12 * (1 + float(np.abs(b).max())):
            break
        w = 1.0 / np.sqrt(1 + (r / (2.385 * scale)) ** 2)
        x = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)[0]
    return x


def _fit_plane(pts: np.ndarray, weight: np.ndarray, label: int) -> tuple[np.ndarray, float]:
    """Plane (unit normal, offset) through triangulated spots, robustly: least median of
    squares over random point triples, then Cauchy-reweighted total least squares.

    A whole orientation group can triangulate badly (another group's homography inverted near
    its noisy horizon), so a plain fit can tilt the plane completely; exact data has no such
    points and comes out exact.
    """
    rng = np.random.default_rng(0)  # deterministic: the same samples give the same result
    tri = rng.integers(0, len(pts), size=(300, 3))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normals = _cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-9 * (1 + np.abs(pts).max()) ** 2
    if not np.any(ok):
        raise LaserCalibrationError(f"the spots of plane {label} lie on one line; use "
                                    "translations along three different directions")
    normals = normals[ok] / length[ok, None]
    offsets = np.sum(normals * a[ok], axis=1)
    med = np.median(np.abs(pts @ normals.T - offsets), axis=0)
    n, dist = normals[np.argmin(med)], float(offsets[np.argmin(med)])
    for _ in range(8):
        r = pts @ n - dist
        scale = 1.4826 * float(np.median(np.abs(r)))
        if scale <= 1e-12 * (1 + np.abs(pts).max()):
            break
        w = weight / (1 + (r / (2.385 * scale)) ** 2)
        centre = (w[:, None] * pts).sum(axis=0) / w.sum()
        n = np.linalg.svd(np.sqrt(w)[:, None] * (pts - centre), full_matrices=False)[2][-1]
        dist = float(n @ centre)
    return n, dist


def _interpolation_weight(uv: np.ndarray, spots: np.ndarray) -> np.ndarray:
    """Down-weights pixels far outside the spots a group homography was fitted on."""
    c = spots.mean(axis=0)
    spread2 = np.mean(np.sum((spots - c) ** 2, axis=1))
    return 1.0 / (1.0 + np.sum((uv - c) ** 2, axis=1) / spread2)


def _closest_points(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Midpoints of the common perpendiculars of line pairs (p1 + s d1, p2 + t d2)."""
    w = p1 - p2
    a, b, c = np.sum(d1 * d1, 1), np.sum(d1 * d2, 1), np.sum(d2 * d2, 1)
    dd, e = np.sum(d1 * w, 1), np.sum(d2 * w, 1)
    den = a * c - b * b
    s = (b * e - c * dd) / den
    t = (a * e - b * dd) / den
    return 0.5 * (p1 + s[:, None] * d1 + p2 + t[:, None] * d2)


def _check_depth(X: np.ndarray, plane_labels: list[int]) -> None:
    """Refuse spots that lie (nearly) on one plane before the DLT, which needs depth: without
    it the DLT's answer is noise, and ends as spots behind the camera or a refinement that
    fails, which point at the wrong cause."""
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    ratio = sv[2] / sv[1]
    if ratio < MIN_DEPTH_RATIO:
        names = [str(v) for v in plane_labels]
        listed = ", ".join(names[:-1]) + " and " + names[-1]
        raise LaserCalibrationError(
            f"planes {listed} are (nearly) one plane: their spots lie within "
            f"{sv[2] / math.sqrt(len(X)):.1f} mm RMS of a common plane ({100 * ratio:.1f}% of "
            f"their spread; the camera needs {100 * MIN_DEPTH_RATIO:.0f}%); tilt or move the "
            "plane between them, or give them one plane label (one-plane calibration)")


def _camera_from_points(X: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DLT of the 3×4 camera from non-coplanar points, then K, R_BC and centre by RQ."""
    xc, xs = _normalizer(X, "the spots")
    uc, us = _normalizer(uv, "the spot pixels")
    A = _dlt_rows((X - xc) * xs, (uv - uc) * us)
    Pn = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    P = np.linalg.solve(_normalizing_matrix(uc, us), Pn @ _normalizing_matrix(xc, xs))
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    K, R_CB = _rq(M)
    K = K / K[2, 2]
    centre = -np.linalg.solve(M, P[:, 3])
    depth = (X - centre) @ R_CB[2]
    if np.median(depth) < 0:
        raise LaserCalibrationError("the spots reconstruct behind the camera; check the sign "
                                    "conventions of the tool poses")
    return K, R_CB.T, centre


def _rq(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = K R with K upper triangular, positive diagonal, R a rotation (det M > 0)."""
    Pm = np.flipud(np.eye(3))
    Q, R = np.linalg.qr((Pm @ M).T)
    K = Pm @ R.T @ Pm
    Rot = Pm @ Q.T
    S = np.diag(np.sign(np.diag(K)))
    return K @ S, S @ Rot


def _camera_from_plane(X: np.ndarray, uv: np.ndarray, a: np.ndarray, pp: tuple[float, float],
                       image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera from one plane: homography, then fu, fv with a fixed principal point and no skew
    (Zhang's two constraints become linear in 1/fu², 1/fv²)."""
    n = a / np.linalg.norm(a)
    e1, e2 = perp_basis(n)
    origin = X.mean(axis=0)
    s2 = np.column_stack([(X - origin) @ e1, (X - origin) @ e2])
    H = _homography(s2, uv)
    T = np.array([[1, 0, pp[0]], [0, 1, pp[1]], [0, 0, 1.0]])
    Hp = np.linalg.solve(T, H)
    h1, h2 = Hp[:, 0], Hp[:, 1]
    A = np.array([[h1[0] * h2[0], h1[1] * h2[1]],
                  [h1[0] ** 2 - h2[0] ** 2, h1[1] ** 2 - h2[1] ** 2]])
    b = -np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    ok = False
    if abs(np.linalg.det(A)) > 1e-12 * np.abs(A).max() ** 2:
        wu, wv = np.linalg.solve(A, b)
        ok = wu > 0 and wv > 0
    if not ok:  # near-degenerate tilt (or noise): assume square pixels
        col = A.sum(axis=1)
        w_ = float(col @ b / (col @ col)) if col @ col > 0 else -1.0
        wu = wv = w_ if w_ > 0 else (1.0 / max(image_size)) ** 2
    fu, fv = 1 / math.sqrt(wu), 1 / math.sqrt(wv)
    K = np.array([[fu, 0, pp[0]], [0, fv, pp[1]], [0, 0, 1.0]])
    G = np.linalg.solve(K, H)
    scale = 2.0 / (np.linalg.norm(G[:, 0]) + np.linalg.norm(G[:, 1]))
    G *= scale
    if G[2, 2] < 0:  # the plane origin must lie in front of the camera
        G = -G
    r1, r2 = G[:, 0], G[:, 1]
    R_CB_basis = np.column_stack([r1, r2, np.cross(r1, r2)])
    R_CB = nearest_rotation(R_CB_basis @ np.column_stack([e1, e2, n]).T)
    t_BC = origin - R_CB.T @ G[:, 2]
    return K, R_CB.T, t_BC


def _dlt_rows(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The direct-linear-transform equations of a projective map from normalised points
    (N, d) to normalised pixels (N, 2): two rows of 3(d + 1) per point (d = 2: a homography,
    d = 3: a 3×4 camera)."""
    h = np.column_stack([src, np.ones(len(src))])
    zero = np.zeros_like(h)
    A = np.empty((2 * len(src), 3 * h.shape[1]))
    A[0::2] = np.hstack([h, zero, -dst[:, :1] * h])
    A[1::2] = np.hstack([zero, h, -dst[:, 1:2] * h])
    return A


def _normalizing_matrix(c: np.ndarray, s: float) -> np.ndarray:
    """The homogeneous matrix of x -> (x - c) s (the normalisation of `_normalizer`)."""
    T = np.eye(len(c) + 1)
    T[:-1, :-1] *= s
    T[:-1, -1] = -s * c
    return T


def _dlt_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.svd(_dlt_rows(src, dst), full_matrices=False)[2][-1].reshape(3, 3)


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    sc, ss = _normalizer(src, "the spots on the plane")
    dc, ds = _normalizer(dst, "the spot pixels")
    Hn = _dlt_homography((src - sc) * ss, (dst - dc) * ds)
    return np.linalg.solve(_normalizing_matrix(dc, ds), Hn @ _normalizing_matrix(sc, ss))


# -- refinement ---------------------------------------------------------------------------------


@dataclass
class LaserResult:
    initial: np.ndarray
    refined: np.ndarray
    sigma: dict[str, Any]
    sigma_x: np.ndarray  # per parameter of `refined`, 0 where fixed
    rms_px: float
    n_samples: int
    n_planes: int
    plane_labels: list[int]
    free: np.ndarray
    fixed: list[dict[str, Any]]
    image_size: tuple[int, int]
    starts: list[dict[str, Any]]
    elapsed_s: float
    warnings: list[str] = field(default_factory=list)

    @property
    def T_base_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = rot_zyx(*self.refined[I_EULER])
        T[:3, 3] = self.refined[I_T]
        return T

    def to_json(self) -> dict[str, Any]:
        """The result document of DESIGN §10 plus what registration and review need."""
        return {
            "initial": params_dict(self.initial, self.n_planes),
            "refined": params_dict(self.refined, self.n_planes),
            "sigma": self.sigma,
            "rms_px": self.rms_px,
            "n_samples": self.n_samples,
            "n_planes": self.n_planes,
            "plane_labels": self.plane_labels,
            "image_size": list(self.image_size),
            "fixed": self.fixed,
            "T_base_cam": self.T_base_cam.tolist(),
            "starts": self.starts,
            "warnings": self.warnings,
        }


def free_mask(n_planes: int, *, fix_principal_point: bool, distortion: str) -> np.ndarray:
    if distortion not in DISTORTION_MODES:
        raise LaserCalibrationError(f"distortion must be one of {', '.join(DISTORTION_MODES)}")
    free = np.ones(n_params(n_planes), dtype=bool)
    if fix_principal_point:
        free[[I_AC, I_U0, I_V0]] = False
    if distortion == "none":
        free[I_DIST] = False
    elif distortion == "radial":
        free[I_TANGENTIAL] = False
    return free


def refine(samples: LaserSamples, x0: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, bool]:
    """Levenberg-Marquardt on the reprojection error over the free parameters of x0."""
    def full(z):
        x = x0.astype(z.dtype).copy()
        x[free] = z
        return x

    def res(z):
        return residuals(samples, full(z))

    def jac(z):
        return _complex_step_jacobian(lambda xb: residuals(samples, xb), full(z), free)

    with np.errstate(all="ignore"):
        sol = _least_squares(res, x0[free], jac=jac, method="lm", x_scale="jac",
                             ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=100)
    return full(sol.x), bool(sol.success) and bool(np.all(np.isfinite(sol.x)))


def residuals(samples: LaserSamples, x: np.ndarray) -> np.ndarray:
    """Reprojection residuals (u, v per spot, px) of parameter vector(s) x, batched over its
    leading axes (the complex-step Jacobian passes one perturbed vector per free parameter)."""
    uv = project(x, samples.R_BE, samples.p_BE_mm, samples.plane, samples.n_planes)[0]
    r = uv - samples.uv_px
    return r.reshape(r.shape[:-2] + (-1,))


def rms_error(samples: LaserSamples, x: np.ndarray) -> float:
    """RMS of the spots' reprojection distances, px."""
    r = residuals(samples, x)
    return float(np.sqrt(2.0 * np.mean(r * r)))  # r holds u and v of each spot


def check_solution(samples: LaserSamples, x: np.ndarray) -> str | None:
    """Why x is not physical (mirror solution, points behind the camera), or None."""
    if not np.all(np.isfinite(x)):
        return "non-finite parameters"
    if x[I_FU] <= 0 or x[I_FV] <= 0:
        return "negative focal length (mirror solution)"
    _, z, _ = project(x, samples.R_BE, samples.p_BE_mm, samples.plane, samples.n_planes)
    if not np.all(np.isfinite(z)) or np.any(z <= 0):
        return f"{int(np.sum(~(z > 0)))} spots behind the camera"
    return None


def canonical(samples: LaserSamples, x: np.ndarray) -> np.ndarray:
    """One representative of equivalent parameter vectors: angles wrapped to (-pi, pi], the
    camera's phi in [-pi/2, pi/2], and the beam sense with the spot ahead of the pointer (the
    sense is not observable: both senses are the same line)."""
    x = x.copy()
    x[I_EULER] = euler_zyx(rot_zyx(*x[I_EULER]))
    _, _, lam = project(x, samples.R_BE, samples.p_BE_mm, samples.plane, samples.n_planes)
    d = laser_direction(x[I_LTH], x[I_LPH])
    if np.median(lam) < 0:
        d = -d
    x[I_LTH] = math.atan2(d[1], d[0])
    x[I_LPH] = math.acos(max(-1.0, min(1.0, d[2])))
    return x


def sigmas(samples: LaserSamples, x: np.ndarray,
           free: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """Standard deviations from the Jacobian, scaled by the residual variance: per parameter
    (vector, 0 where fixed) and propagated to every reported quantity (the sigma P object)."""
    n_planes = samples.n_planes
    J = _complex_step_jacobian(lambda xb: residuals(samples, xb), x, free)
    r = residuals(samples, x)
    dof = max(1, len(r) - int(free.sum()))
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    G = _complex_step_jacobian(lambda xx: _derived(xx, n_planes), x, free)
    var = np.einsum("ij,jk,ik->i", G, cov, G)
    sigma_x = np.zeros(len(x))
    sigma_x[free] = np.sqrt(np.clip(np.diag(cov), 0, None))
    return _unflatten(np.sqrt(np.clip(var, 0, None)), n_planes), sigma_x


def _fixed_list(x: np.ndarray, free: np.ndarray, n_planes: int, distortion: str,
                user_pp: bool) -> list[dict[str, Any]]:
    out = []
    if not free[I_U0]:
        why = ("one plane identifies only the focal lengths" if n_planes == 1
               else "principal point given on the command line")
        where = "--principal-point" if user_pp else "the image centre"
        for i, name in ((I_U0, "u0"), (I_V0, "v0")):
            out.append({"name": name, "value": float(x[i]), "reason": f"{why}; fixed at {where}"})
        out.append({"name": "alpha_c", "value": 0.0, "reason": f"{why}; zero skew assumed"})
    for i, name in zip(range(I_DIST.start, I_DIST.stop), PARAM_NAMES[I_DIST]):
        if not free[i]:
            out.append({"name": name, "value": 0.0,
                        "reason": f"not estimated with --distortion {distortion}"})
    return out


def spot_outside(uv_px: Any, image_size: tuple[int, int]) -> str | None:
    """Why a spot cannot be in the image, or None. Pixel centres run from 0 to W-1, so any
    detected spot lies in [-0.5, W-0.5] × [-0.5, H-0.5]; one outside means a wrong image size,
    which a single plane would not reveal: its principal point is fixed at the image centre."""
    (u, v), (w, h) = uv_px, image_size
    if -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5:
        return None
    return f"spot ({u:g}, {v:g}) px lies outside the {w}x{h} image; check the image size"


def calibrate(samples: LaserSamples, image_size: tuple[int, int], *,
              principal_point: tuple[float, float] | None = None, distortion: str = "none",
              initial: np.ndarray | None = None, bad_rms_px: float = 10.0) -> LaserResult:
    """Closed form, then LM; a second start when the first ends unphysical or with a poor fit.

    ``initial`` replaces the closed form as the first start (for re-runs from a stored result).
    The second start keeps the geometry of the closed form but resets the intrinsics to the
    image centre and a common focal length, and refines in two stages (pinhole, then the
    requested model), which avoids the basins that a wild closed-form principal point leads to.
    """
    t0 = time.perf_counter()
    w, h = image_size
    for sample_id, uv in zip(samples.sample_ids, samples.uv_px):
        outside = spot_outside(uv, image_size)
        if outside:
            raise LaserCalibrationError(f"sample {sample_id}: {outside}")
    n_planes = samples.n_planes
    fix_pp = n_planes == 1 or principal_point is not None
    pp = principal_point or ((w - 1) / 2.0, (h - 1) / 2.0)
    x_cf = closed_form(samples, image_size, principal_point=pp)
    x_start = x_cf.copy() if initial is None else np.asarray(initial, dtype=float).copy()
    if fix_pp:
        x_start[I_U0], x_start[I_V0], x_start[I_AC] = pp[0], pp[1], 0.0
    free = free_mask(n_planes, fix_principal_point=fix_pp, distortion=distortion)

    starts = []
    x1, ok1 = refine(samples, x_start, free)
    why1 = check_solution(samples, x1) or (None if ok1 else "did not converge")
    rms1 = rms_error(samples, x1) if why1 is None else math.inf
    starts.append({"start": "closed form" if initial is None else "given",
                   "rms_px": rms1 if math.isfinite(rms1) else None, "rejected": why1})
    best, best_rms = (x1, rms1) if why1 is None else (None, math.inf)

    if why1 is not None or rms1 > bad_rms_px:
        x2 = x_cf.copy()
        f = math.sqrt(abs(x2[I_FU] * x2[I_FV])) or float(max(w, h))
        x2[I_FU] = x2[I_FV] = f
        x2[I_U0], x2[I_V0], x2[I_AC] = pp[0], pp[1], 0.0
        x2[I_DIST] = 0.0
        stage1 = free_mask(n_planes, fix_principal_point=True, distortion="none")
        x2, _ = refine(samples, x2, stage1)
        x2, ok2 = refine(samples, x2, free)
        why2 = check_solution(samples, x2) or (None if ok2 else "did not converge")
        rms2 = rms_error(samples, x2) if why2 is None else math.inf
        starts.append({"start": "reset intrinsics, staged", "rms_px": rms2 if math.isfinite(rms2)
                       else None, "rejected": why2})
        if rms2 < best_rms:
            best, best_rms = x2, rms2
    if best is None:
        raise LaserCalibrationError(
            "refinement found no physical solution (" + "; ".join(
                f"{s['start']}: {s['rejected']}" for s in starts) + ")")
    best = canonical(samples, best)
    sigma, sigma_x = sigmas(samples, best, free)
    result = LaserResult(
        initial=x_cf, refined=best, sigma=sigma, sigma_x=sigma_x, rms_px=best_rms,
        n_samples=len(samples), n_planes=n_planes, plane_labels=samples.plane_labels,
        free=free,
        fixed=_fixed_list(best, free, n_planes, distortion, principal_point is not None),
        image_size=(int(w), int(h)), starts=starts, elapsed_s=time.perf_counter() - t0)
    result.warnings = _warnings(samples, result)
    return result


def _warnings(samples: LaserSamples, result: LaserResult) -> list[str]:
    out = []
    for gid in np.unique(samples.group):
        idx = np.flatnonzero(samples.group == gid)
        R0 = nearest_rotation(samples.R_BE[idx].mean(axis=0))
        worst = max(rotation_angle(R0.T @ samples.R_BE[i]) for i in idx)
        if math.degrees(worst) > 1.0:
            out.append(f"orientation group of sample {samples.sample_ids[idx[0]]}: the tool "
                       f"rotated by {math.degrees(worst):.1f}° during the translations "
                       "(the protocol wants pure translations)")
    if result.rms_px > 5.0:
        out.append(f"reprojection RMS {result.rms_px:.1f} px is large; check spot detection "
                   "and the tracker-camera synchronisation")
    return out


# -- samples CSV (DESIGN §10) -------------------------------------------------------------------

CSV_COLUMNS = ("sample", "plane", "group", "px", "py", "pz", "qw", "qx", "qy", "qz",
               "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33", "u", "v")
_QUAT = ("qw", "qx", "qy", "qz")
_MAT = ("r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33")
_ROT_TOL_RAD = 5e-3


class SamplesFileError(ValueError):
    """A malformed samples CSV; the message names the file, line and column."""


def read_samples_csv(path: Any, image_size: tuple[int, int] | None = None) -> LaserSamples:
    """Parse a samples CSV. The rotation may be given as quaternion, matrix or both (then they
    must agree); an empty ``group`` column everywhere means groups are found from the poses.
    With ``image_size`` a spot outside the image is refused here, where its line is known."""
    from pathlib import Path

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SamplesFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = decode(data, path)
    except NotUtf8 as exc:
        raise SamplesFileError(str(exc)) from None
    records = _csv_records(path, text)
    first = next(records, None)
    if first is None:
        raise SamplesFileError(f"{path}: empty file (expected header {','.join(CSV_COLUMNS)})")
    where, header = first
    header = [h.strip() for h in header]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise SamplesFileError(f"{path} {where}: missing column(s) {', '.join(missing)}")
    twice = [c for c in CSV_COLUMNS if header.count(c) > 1]
    if twice:
        raise SamplesFileError(f"{path} {where}: column {twice[0]!r} appears "
                               f"{header.count(twice[0])} times")
    col = {c: header.index(c) for c in CSV_COLUMNS}
    ids, planes, groups, Rs, ps, uvs, wheres = [], [], [], [], [], [], []
    for where, row in records:
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise SamplesFileError(f"{path} {where}: expected {len(header)} fields, "
                                   f"got {len(row)}")
        cell = {c: row[col[c]].strip() for c in CSV_COLUMNS}

        def num(name: str, cell=cell, where=where) -> float:
            text = cell[name]
            try:
                value = float(text)
            except ValueError:
                raise SamplesFileError(f"{path} {where}: column {name!r}: not a number: "
                                       f"{text!r}") from None
            if not math.isfinite(value):
                raise SamplesFileError(f"{path} {where}: column {name!r}: not finite")
            return value

        if not cell["plane"]:
            raise SamplesFileError(f"{path} {where}: column 'plane' is empty")
        try:
            plane = int(cell["plane"])
        except ValueError:
            raise SamplesFileError(f"{path} {where}: column 'plane': not an integer: "
                                   f"{cell['plane']!r}") from None
        p = [num(c) for c in ("px", "py", "pz")]
        uv = [num("u"), num("v")]
        outside = spot_outside(uv, image_size) if image_size is not None else None
        if outside:
            raise SamplesFileError(f"{path} {where}: {outside}")
        has_q = all(cell[c] for c in _QUAT)
        has_m = all(cell[c] for c in _MAT)
        if not (has_q or has_m):
            raise SamplesFileError(f"{path} {where}: no rotation (give qw..qz or r11..r33)")
        R = None
        if has_m:
            M = np.array([num(c) for c in _MAT]).reshape(3, 3)
            if np.linalg.norm(M.T @ M - np.eye(3)) > 1e-3 or np.linalg.det(M) < 0:
                raise SamplesFileError(f"{path} {where}: r11..r33 is not a rotation matrix")
            R = nearest_rotation(M)
        if has_q:
            q = np.array([num(c) for c in _QUAT])
            if abs(np.linalg.norm(q) - 1) > 1e-3:
                raise SamplesFileError(f"{path} {where}: quaternion is not unit length")
            Rq = quat_to_matrix(q)
            if R is not None and rotation_angle(R.T @ Rq) > _ROT_TOL_RAD:
                raise SamplesFileError(f"{path} {where}: quaternion and matrix disagree "
                                       f"by {math.degrees(rotation_angle(R.T @ Rq)):.2f}°")
            R = Rq if R is None else R
        ids.append(cell["sample"] or str(len(ids)))
        planes.append(plane)
        groups.append(cell["group"])
        Rs.append(R)
        ps.append(p)
        uvs.append(uv)
        wheres.append(where)
    if not ids:
        raise SamplesFileError(f"{path}: no samples")
    if any(groups) and not all(groups):
        where = wheres[[bool(g) for g in groups].index(False)]
        raise SamplesFileError(f"{path} {where}: column 'group' is empty here but not "
                               "elsewhere (fill it everywhere or nowhere)")
    plane_labels = sorted(set(planes))
    plane_idx = np.array([plane_labels.index(p) for p in planes])
    R_BE = np.asarray(Rs)
    if all(groups):
        keys = sorted({(p, g) for p, g in zip(plane_idx, groups)},
                      key=lambda k: (k[0], _natural(k[1])))
        group_idx = np.array([keys.index((p, g)) for p, g in zip(plane_idx, groups)])
    else:
        group_idx = infer_groups(R_BE, plane_idx)
    return LaserSamples(R_BE, np.asarray(ps), np.asarray(uvs), plane_idx, group_idx, ids,
                        plane_labels)


def _csv_records(path: Any, text: str) -> Iterator[tuple[str, list[str]]]:
    """Each CSV record with where it is ("line 7", or "lines 7-80" when a quoted field runs
    on, as an unclosed quote does); csv's own errors (a field over its size limit) become
    SamplesFileError there instead of a traceback."""
    import csv
    import io

    reader = csv.reader(io.StringIO(text, newline=""))
    start = 1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise SamplesFileError(f"{path} line {start}: {exc}") from None
        end = reader.line_num
        yield (f"line {start}" if end == start else f"lines {start}-{end}"), row
        start = end + 1


def _natural(label: str) -> tuple:
    return (0, int(label), "") if label.lstrip("-").isdigit() else (1, 0, label)


def infer_groups(R_BE: np.ndarray, plane: np.ndarray, tol_deg: float = 2.0) -> np.ndarray:
    """Orientation groups from the poses: consecutive samples on one plane whose rotation stays
    within `tol_deg` of the group's first sample."""
    out = np.zeros(len(R_BE), dtype=int)
    g = 0
    for i in range(1, len(R_BE)):
        start = np.flatnonzero(out[:i] == out[i - 1])[0]
        same = plane[i] == plane[i - 1] and \
            math.degrees(rotation_angle(R_BE[start].T @ R_BE[i])) < tol_deg
        if not same:
            g += 1
        out[i] = g
    return out


def csv_row(sample_id: str, plane_label: int, group_label: int, R_BE: np.ndarray,
            p_BE_mm: np.ndarray, uv_px: np.ndarray) -> list[str]:
    """One samples-CSV row in CSV_COLUMNS order (quaternion and matrix both filled)."""
    R = np.asarray(R_BE, dtype=float)
    return [str(sample_id), str(plane_label), str(group_label),
            *(f"{v:.6f}" for v in p_BE_mm), *(f"{v:.9f}" for v in matrix_to_quat(R)),
            *(f"{v:.9f}" for v in R.ravel()), *(f"{v:.4f}" for v in uv_px)]


def write_samples_csv(path: Any, samples: LaserSamples) -> None:
    """Write samples in the contract layout, planes under their labels, groups numbered
    from 1."""
    import csv
    from pathlib import Path

    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for i in range(len(samples)):
            w.writerow(csv_row(samples.sample_ids[i], samples.plane_labels[samples.plane[i]],
                               int(samples.group[i]) + 1, samples.R_BE[i], samples.p_BE_mm[i],
                               samples.uv_px[i]))
