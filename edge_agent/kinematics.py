"""Grip aperture, transport speed and the per-trial RTG metrics (DESIGN §5).

Positions are resampled onto a uniform grid at the median frame interval first: the
Butterworth filter and the central difference assume uniform sampling, and a camera that
dropped frames does not deliver it. Gaps up to `max_gap_s` are interpolated; longer gaps stay
NaN and split the signal into segments that are filtered separately, so no value is invented
across a long gap.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class KinematicsParams:
    wrist_cutoff_hz: float = 6.0
    digit_cutoff_hz: float = 10.0
    filter_order: int = 4
    max_gap_s: float = 0.1
    onset_speed_mm_s: float = 50.0
    onset_hold_s: float = 0.05
    sparc_cutoff_hz: float = 10.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class Kinematics:
    """Filtered signals on the uniform grid `t_s` (seconds, same origin as the input)."""

    t_s: np.ndarray
    wrist_mm: np.ndarray  # (N, 3)
    thumb_mm: np.ndarray
    index_mm: np.ndarray
    aperture_mm: np.ndarray
    wrist_speed_mm_s: np.ndarray


def uniform_grid(t_s: np.ndarray) -> np.ndarray:
    if len(t_s) < 2:
        return np.asarray(t_s, dtype=float)
    dt = float(np.median(np.diff(t_s)))
    if dt <= 0:
        raise ValueError("timestamps must increase")
    n = int(round((t_s[-1] - t_s[0]) / dt)) + 1
    return t_s[0] + dt * np.arange(n)


def resample(t_s: np.ndarray, x: np.ndarray, grid: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Linear interpolation of (N, D) `x` onto `grid`, NaN where the nearest valid samples
    around a grid point are more than `max_gap_s` apart. A grid point up to half a grid step
    beyond the first or last sample takes that sample's value: a uniform grid over jittered
    stamps may overshoot the last one by a fraction of a step, and its end must not be lost."""
    x = np.asarray(x, dtype=float).reshape(len(t_s), -1)
    out = np.full((len(grid), x.shape[1]), np.nan)
    valid = np.all(np.isfinite(x), axis=1)
    tv, xv = t_s[valid], x[valid]
    if len(tv) == 0:
        return out
    idx = np.searchsorted(tv, grid)
    lo = np.clip(idx - 1, 0, len(tv) - 1)
    hi = np.clip(idx, 0, len(tv) - 1)
    exact = np.isclose(tv[hi], grid, rtol=0, atol=1e-9) | np.isclose(tv[lo], grid, rtol=0, atol=1e-9)
    reach = 0.5 * float(grid[1] - grid[0]) if len(grid) > 1 else 0.0
    inside = (grid >= tv[0] - reach - 1e-9) & (grid <= tv[-1] + reach + 1e-9)
    span = tv[hi] - tv[lo]
    ok = inside & (exact | (span <= max_gap_s + 1e-9))
    for d in range(x.shape[1]):
        out[ok, d] = np.interp(grid[ok], tv, xv[:, d])
    return out


def lowpass(x: np.ndarray, fs_hz: float, cutoff_hz: float, order: int) -> np.ndarray:
    """Zero-phase Butterworth low-pass of each finite run of (N, D) `x`."""
    # Imported here: scipy.signal takes about a second to import, which every CLI command
    # (they all load the config, hence this module) would otherwise pay at start-up.
    from scipy.signal import butter, sosfiltfilt

    out = np.array(x, dtype=float)
    if cutoff_hz <= 0 or cutoff_hz >= fs_hz / 2:
        return out
    sos = butter(order, cutoff_hz, fs=fs_hz, output="sos")
    finite = np.all(np.isfinite(out), axis=1)
    for start, stop in _runs(finite):
        seg = out[start:stop]
        padlen = min(3 * (2 * len(sos) + 1), len(seg) - 1)
        if len(seg) > 2 * order:
            out[start:stop] = sosfiltfilt(sos, seg, axis=0, padlen=padlen)
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def compute(t_s: np.ndarray, thumb_mm: np.ndarray, index_mm: np.ndarray, wrist_mm: np.ndarray,
            params: KinematicsParams = KinematicsParams()) -> Kinematics:
    """Filtered positions, aperture and wrist speed from raw per-frame points (NaN = missing).

    Samples are put in time order first (keeping the first of equal stamps): a source whose
    stamps jitter across each other must not turn into speed spikes."""
    t_s = np.asarray(t_s, dtype=float)
    t_s, first = np.unique(t_s, return_index=True)
    thumb_mm, index_mm, wrist_mm = (np.asarray(x, dtype=float).reshape(-1, 3)[first]
                                    for x in (thumb_mm, index_mm, wrist_mm))
    grid = uniform_grid(t_s)
    if len(grid) < 2:
        empty = np.full((len(grid), 3), np.nan)
        return Kinematics(grid, empty, empty, empty, np.full(len(grid), np.nan),
                          np.full(len(grid), np.nan))
    fs = 1.0 / (grid[1] - grid[0])
    g = lambda x, fc: lowpass(resample(t_s, x, grid, params.max_gap_s), fs, fc, params.filter_order)
    wrist = g(wrist_mm, params.wrist_cutoff_hz)
    thumb = g(thumb_mm, params.digit_cutoff_hz)
    index = g(index_mm, params.digit_cutoff_hz)
    aperture = np.linalg.norm(thumb - index, axis=1)
    speed = central_speed(wrist, grid[1] - grid[0])
    return Kinematics(grid, wrist, thumb, index, aperture, speed)


def central_speed(pos_mm: np.ndarray, dt_s: float) -> np.ndarray:
    """Norm of the central difference; one-sided at the ends of each finite run."""
    speed = np.full(len(pos_mm), np.nan)
    finite = np.all(np.isfinite(pos_mm), axis=1)
    for start, stop in _runs(finite):
        if stop - start >= 2:
            v = np.gradient(pos_mm[start:stop], dt_s, axis=0)
            speed[start:stop] = np.linalg.norm(v, axis=1)
    return speed


def find_onset_offset(t_s: np.ndarray, speed: np.ndarray, go_s: float,
                      params: KinematicsParams) -> tuple[int | None, int | None]:
    """Onset: first sample after GO where speed stays above threshold for `onset_hold_s`;
    offset: first later sample where it stays below for the same time."""
    if len(t_s) < 2:
        return None, None
    dt = t_s[1] - t_s[0]
    # k samples in a row span (k - 1) * dt: staying above for the hold time needs one more
    # than the hold in frames (4 at 60 fps for 50 ms, so a 33 ms twitch is no onset)
    hold = int(math.ceil(params.onset_hold_s / dt - 1e-9)) + 1
    above = np.where(np.isfinite(speed), speed > params.onset_speed_mm_s, False)
    below = np.where(np.isfinite(speed), speed < params.onset_speed_mm_s, False)
    start = int(np.searchsorted(t_s, go_s))
    onset = _first_sustained(above, start, hold)
    if onset is None:
        return None, None
    return onset, _first_sustained(below, onset + 1, hold)


def _first_sustained(mask: np.ndarray, start: int, hold: int) -> int | None:
    run = 0
    for i in range(start, len(mask)):
        run = run + 1 if mask[i] else 0
        if run >= hold:
            return i - hold + 1
    return None


def trial_metrics(k: Kinematics, go_s: float, params: KinematicsParams = KinematicsParams()
                  ) -> dict[str, float | None]:
    """The per-trial metrics; a metric that cannot be computed is None, never a guess.

    Onset and offset times are where the speed crosses the threshold, interpolated between
    the two samples around the crossing: at 60 fps the sample itself would bias reaction time
    late by half a frame on average (8 ms, 2-3 % of a typical reaction time).

    A long gap (one that `compute` kept as NaN) hides what happened in it: an onset or offset
    found after a gap may have been inside it, and a peak or a path length over a window
    with a gap leaves out the part that was not seen (a hidden grasp is where the aperture
    peaks). So each metric needs its whole span seen: reaction time the wrist from GO to the
    onset, the movement-window metrics the wrist from onset to offset, and the aperture
    metrics both digits over that window.
    """
    names = ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "time_to_peak_speed_s",
             "time_to_peak_speed_pct", "peak_aperture_mm", "time_to_peak_aperture_s",
             "time_to_peak_aperture_pct", "deceleration_time_s", "path_length_mm",
             "log_dimensionless_jerk", "sparc")
    m: dict[str, float | None] = dict.fromkeys(names)
    on, off = find_onset_offset(k.t_s, k.wrist_speed_mm_s, go_s, params)
    if on is None:
        return m
    t, speed_all = k.t_s, k.wrist_speed_mm_s
    go_i = int(np.searchsorted(t, go_s))
    # from GO, and from the sample before the onset that the crossing is interpolated from
    if not np.all(np.isfinite(speed_all[max(min(go_i, on - 1), 0):on + 1])):
        return m
    t_on = _crossing_s(t, speed_all, on, params.onset_speed_mm_s)
    m["reaction_time_s"] = float(t_on - go_s)
    if off is None or not np.all(np.isfinite(speed_all[on:off + 1])):
        return m
    t_off = _crossing_s(t, speed_all, off, params.onset_speed_mm_s)
    mt = float(t_off - t_on)
    m["movement_time_s"] = mt
    win = slice(on, off + 1)
    speed = speed_all[win]
    ip = int(np.argmax(speed))
    m["peak_speed_mm_s"] = float(speed[ip])
    m["time_to_peak_speed_s"] = float(t[on + ip] - t_on)
    m["time_to_peak_speed_pct"] = 100.0 * m["time_to_peak_speed_s"] / mt if mt > 0 else None
    m["deceleration_time_s"] = float(t_off - t[on + ip])
    m["log_dimensionless_jerk"] = log_dimensionless_jerk(speed, t[1] - t[0])
    m["sparc"] = sparc(speed, 1.0 / (t[1] - t[0]), params.sparc_cutoff_hz)
    ap = k.aperture_mm[win]
    if np.all(np.isfinite(ap)):
        ia = int(np.argmax(ap))
        m["peak_aperture_mm"] = float(ap[ia])
        m["time_to_peak_aperture_s"] = float(t[on + ia] - t_on)
        m["time_to_peak_aperture_pct"] = 100.0 * m["time_to_peak_aperture_s"] / mt if mt > 0 else None
    m["path_length_mm"] = float(np.sum(np.linalg.norm(np.diff(k.wrist_mm[win], axis=0), axis=1)))
    return m


def _crossing_s(t: np.ndarray, speed: np.ndarray, i: int, threshold: float) -> float:
    """Time where `speed` crosses `threshold` between samples i-1 and i (t[i] if it cannot
    be interpolated)."""
    if i == 0 or not (np.isfinite(speed[i - 1]) and np.isfinite(speed[i])):
        return float(t[i])
    a, b = speed[i - 1] - threshold, speed[i] - threshold
    if a == b or a * b > 0:
        return float(t[i])
    return float(t[i - 1] + (t[i] - t[i - 1]) * a / (a - b))


def log_dimensionless_jerk(speed: np.ndarray, dt_s: float) -> float | None:
    """Speed-based LDLJ (Balasubramanian et al. 2015): -ln((T³/v_peak²)·∫(d²v/dt²)² dt)."""
    if np.any(~np.isfinite(speed)) or len(speed) < 5:
        return None
    duration = dt_s * (len(speed) - 1)
    v_peak = float(np.max(speed))
    jerk = np.gradient(np.gradient(speed, dt_s), dt_s)
    integral = float(np.trapezoid(jerk**2, dx=dt_s))
    if v_peak <= 0 or integral <= 0:
        return None
    return float(-math.log(duration**3 / v_peak**2 * integral))


def sparc(speed: np.ndarray, fs_hz: float, cutoff_hz: float = 10.0, amp_threshold: float = 0.05,
          padlevel: int = 4) -> float | None:
    """Spectral arc length (Balasubramanian et al. 2015) of a speed profile."""
    if np.any(~np.isfinite(speed)) or len(speed) < 5:
        return None
    nfft = int(2 ** (math.ceil(math.log2(len(speed))) + padlevel))
    freq = np.arange(nfft) * fs_hz / nfft
    mag = np.abs(np.fft.fft(speed, nfft))
    if mag.max() <= 0:
        return None
    keep = freq <= cutoff_hz
    f, m = freq[keep], mag[keep] / mag.max()
    above = np.flatnonzero(m >= amp_threshold)
    if len(above) == 0:
        return None
    f, m = f[: above[-1] + 1], m[: above[-1] + 1]
    df = np.diff(f) / (f[-1] - f[0]) if f[-1] > f[0] else np.zeros(len(f) - 1)
    return float(-np.sum(np.sqrt(df**2 + np.diff(m) ** 2)))


def sample_at(t_s: np.ndarray, x: np.ndarray, at_s: np.ndarray, *,
              clamp: bool) -> np.ndarray:
    """Signal `x(t_s)` read at times `at_s` by linear interpolation.

    NaN where either neighbour is NaN (a gap stays a gap), except at a sample's own time (to
    the clock's 1 ns), which reads that sample: the first one after a gap is there to be read.
    Outside `t_s`: the end values when `clamp` (a trajectory's last frame may fall just past
    the filtered grid), else NaN (a comparison must not invent a reference where there is none).
    """
    out = np.full(len(at_s), np.nan)
    if len(t_s) < 2:
        return out
    use = np.ones(len(at_s), bool) if clamp else (at_s >= t_s[0]) & (at_s <= t_s[-1])
    at = at_s[use]
    idx = np.clip(np.searchsorted(t_s, at), 1, len(t_s) - 1)
    vals = np.interp(at, t_s, x)
    vals[~np.isfinite(x[idx]) | ~np.isfinite(x[idx - 1])] = np.nan
    for j in (idx - 1, idx):
        on_sample = np.abs(t_s[j] - at) <= 1e-9
        vals[on_sample] = x[j][on_sample]
    out[use] = vals
    return out
