"""Camera kinematics against the EM reference (DESIGN §8 `compare`).

EM positions are filtered with the same kinematics as the camera, then interpolated at the
camera timestamps shifted by the offset (`t_em = t_cam + offset_s`). Without a given offset it
is estimated by cross-correlating wrist speed over ±0.5 s, because the two systems' clocks are
usually only roughly aligned when the EM data was exported by other software.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import kinematics as kin
from .textfile import NotUtf8, read_text


class CompareInputError(Exception):
    """A CSV is missing, malformed or has too little data; the message names file and line."""


@dataclass
class Series:
    t_s: np.ndarray
    aperture_mm: np.ndarray
    wrist_speed_mm_s: np.ndarray


def read_camera_csv(path: Path) -> Series:
    rows = _rows(path, ("t_s", "aperture_mm", "wrist_speed_mm_s"))
    t = np.array([_num(r, "t_s", path, i) for i, r in rows])
    ap = np.array([_num(r, "aperture_mm", path, i, missing=True) for i, r in rows])
    sp = np.array([_num(r, "wrist_speed_mm_s", path, i, missing=True) for i, r in rows])
    return Series(t, ap, sp)


def read_em_csv(path: Path, params: kin.KinematicsParams) -> Series:
    """EM CSV (`t_s,sensor,x_mm,y_mm,z_mm,...`) → filtered aperture and wrist speed."""
    rows = _rows(path, ("t_s", "sensor", "x_mm", "y_mm", "z_mm"))
    samples = [(r["sensor"], _num(r, "t_s", path, i),
                [_num(r, k, path, i) for k in ("x_mm", "y_mm", "z_mm")]) for i, r in rows]
    try:
        return em_series(group_by_sensor(samples), params)
    except CompareInputError as exc:
        raise CompareInputError(f"{path}: {exc}") from None


def group_by_sensor(samples: Iterable[tuple[str, float, Sequence[float]]]
                    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(sensor, t_s, (x, y, z) mm) samples → per sensor: times (N,) and positions (N, 3)."""
    grouped: dict[str, tuple[list[float], list[Sequence[float]]]] = {}
    for sensor, t_s, xyz_mm in samples:
        ts, xs = grouped.setdefault(sensor, ([], []))
        ts.append(t_s)
        xs.append(xyz_mm)
    return {k: (np.array(t), np.array(x, dtype=float)) for k, (t, x) in grouped.items()}


def em_series(by_sensor: dict[str, tuple[np.ndarray, np.ndarray]],
              params: kin.KinematicsParams) -> Series:
    """Aperture and wrist speed from per-sensor EM samples (t_s, (N, 3) mm), on the wrist
    sensor's timestamps, filtered exactly as the camera's."""
    missing = {"thumb_tip", "index_tip", "wrist"} - set(by_sensor)
    if missing:
        raise CompareInputError(f"no samples for sensor(s) {', '.join(sorted(missing))} "
                                f"(found: {', '.join(sorted(by_sensor)) or 'none'})")
    t = np.unique(by_sensor["wrist"][0])

    def on_t(name: str) -> np.ndarray:
        ts, xs = by_sensor[name]
        order = np.argsort(ts)
        return kin.resample(ts[order], xs[order], t, params.max_gap_s)

    return camera_series(t, on_t("thumb_tip"), on_t("index_tip"), on_t("wrist"), params)


def camera_series(t_s: np.ndarray, thumb_mm: np.ndarray, index_mm: np.ndarray,
                  wrist_mm: np.ndarray, params: kin.KinematicsParams) -> Series:
    k = kin.compute(t_s, thumb_mm, index_mm, wrist_mm, params)
    return Series(k.t_s, k.aperture_mm, k.wrist_speed_mm_s)


def estimate_offset(cam: Series, em: Series, max_offset_s: float = 0.5, step_s: float = 0.001) -> float:
    """Offset maximising the correlation of wrist speed, refined to `step_s`."""
    best, best_r = 0.0, -np.inf
    for off in np.arange(-max_offset_s, max_offset_s + step_s / 2, step_s):
        em_at = kin.sample_at(em.t_s, em.wrist_speed_mm_s, cam.t_s + off, clamp=False)
        ok = np.isfinite(em_at) & np.isfinite(cam.wrist_speed_mm_s)
        if ok.sum() < 10:
            continue
        r = np.corrcoef(cam.wrist_speed_mm_s[ok], em_at[ok])[0, 1]
        if r > best_r:
            best, best_r = float(off), r
    if not np.isfinite(best_r):
        raise CompareInputError(f"camera and EM data do not overlap within ±{max_offset_s:g} s")
    if abs(best) > max_offset_s - step_s / 2:
        # the correlation still rises at the edge: the true offset lies beyond the search
        raise CompareInputError(f"wrist speed correlates best at the edge of the "
                                f"±{max_offset_s:g} s search ({best:+g} s), so the offset is "
                                "likely outside it; give it with --offset-s")
    return round(best, 6)


def agreement(cam: np.ndarray, ref: np.ndarray) -> dict[str, float | int | None]:
    ok = np.isfinite(cam) & np.isfinite(ref)
    n = int(ok.sum())
    if n < 2:
        return {"n": n, "rmse": None, "mae": None, "r": None, "bias": None, "loa_low": None,
                "loa_high": None}
    d = cam[ok] - ref[ok]
    bias, sd = float(d.mean()), float(d.std(ddof=1))
    r = float(np.corrcoef(cam[ok], ref[ok])[0, 1]) if np.std(cam[ok]) > 0 and np.std(ref[ok]) > 0 else None
    return {"n": n, "rmse": float(math.sqrt(np.mean(d**2))), "mae": float(np.mean(np.abs(d))),
            "r": r, "bias": bias, "loa_low": bias - 1.96 * sd, "loa_high": bias + 1.96 * sd}


def compare(cam: Series, em: Series, offset_s: float | None = None) -> dict:
    if offset_s is None:
        offset_s = estimate_offset(cam, em)
    elif not math.isfinite(offset_s):
        raise CompareInputError(f"--offset-s must be a finite number, not {offset_s}")
    t_em = cam.t_s + offset_s
    em_at = lambda x: kin.sample_at(em.t_s, x, t_em, clamp=False)  # noqa: E731
    result = {
        "offset_s": offset_s,
        "aperture_mm": agreement(cam.aperture_mm, em_at(em.aperture_mm)),
        "wrist_speed_mm_s": agreement(cam.wrist_speed_mm_s, em_at(em.wrist_speed_mm_s)),
    }
    if result["aperture_mm"]["n"] == 0 and result["wrist_speed_mm_s"]["n"] == 0:
        raise CompareInputError(f"camera and EM data do not overlap at offset {offset_s:g} s "
                                f"(camera {cam.t_s.min():g}–{cam.t_s.max():g} s, EM "
                                f"{em.t_s.min():g}–{em.t_s.max():g} s)")
    return result


def _rows(path: Path, needed: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    try:
        text = read_text(path)
    except OSError as exc:
        raise CompareInputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except NotUtf8 as exc:
        raise CompareInputError(str(exc)) from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    missing = [c for c in needed if c not in (reader.fieldnames or [])]
    if missing:
        raise CompareInputError(f"{path}: line 1: missing column(s) {', '.join(missing)}")
    rows = [(i + 2, r) for i, r in enumerate(reader)]
    if len(rows) < 10:
        raise CompareInputError(f"{path}: only {len(rows)} data rows; need at least 10")
    return rows


def _num(row: dict[str, str], key: str, path: Path, line: int, missing: bool = False) -> float:
    value = (row.get(key) or "").strip()
    if value == "" and missing:
        return math.nan
    try:
        number = float(value)
    except ValueError:
        raise CompareInputError(f"{path}: line {line}: {key} is not a number: {value!r}") from None
    if not math.isfinite(number):
        # nan or inf would drop a whole series or break the time axis further on
        blank = " (a missing value is an empty cell)" if missing else ""
        raise CompareInputError(f"{path}: line {line}: {key} is not a finite number: "
                                f"{value!r}{blank}")
    return number
