import numpy as np
import pytest

from edge_agent import kinematics as kin


def reach(t, t0=0.5, duration=1.0, distance=300.0):
    tau = np.clip((t - t0) / duration, 0, 1)
    x = distance * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    return np.stack([x, np.zeros_like(x), np.full_like(x, 500.0)], axis=1)


def test_minimum_jerk_peak_speed_and_timing():
    t = np.arange(0, 3, 1 / 60)
    w = reach(t)
    k = kin.compute(t, w + [0, 40, 0], w - [0, 40, 0], w)
    m = kin.trial_metrics(k, go_s=0.2)
    assert m["peak_speed_mm_s"] == pytest.approx(1.875 * 300, rel=0.02)
    assert m["time_to_peak_speed_pct"] == pytest.approx(50, abs=4)
    assert m["peak_aperture_mm"] == pytest.approx(80, rel=0.01)
    assert m["path_length_mm"] == pytest.approx(300, rel=0.05)
    assert 0.3 < m["reaction_time_s"] < 0.45
    assert m["sparc"] < 0 and m["log_dimensionless_jerk"] < 0


def test_short_gaps_are_interpolated_long_gaps_kept():
    t = np.arange(0, 2, 0.01)
    w = reach(t)
    w[50:55] = np.nan  # 0.05 s
    w[120:150] = np.nan  # 0.3 s
    k = kin.compute(t, w, w, w)
    assert np.all(np.isfinite(k.wrist_mm[50:55]))
    assert np.all(np.isnan(k.wrist_mm[125:145]))


def test_resampling_handles_dropped_frames():
    t = np.arange(0, 3, 1 / 60)
    keep = np.ones(len(t), bool)
    keep[[40, 41, 70, 100]] = False
    w = reach(t)
    k = kin.compute(t[keep], w[keep], w[keep], w[keep])
    assert k.t_s[1] - k.t_s[0] == pytest.approx(1 / 60)
    assert np.nanmax(k.wrist_speed_mm_s) == pytest.approx(562.5, rel=0.02)


def test_no_movement_gives_no_onset_and_none_metrics():
    t = np.arange(0, 2, 0.01)
    w = np.tile([0.0, 0.0, 500.0], (len(t), 1))
    m = kin.trial_metrics(kin.compute(t, w, w, w), go_s=0.1)
    assert all(v is None for v in m.values())


def test_onset_needs_the_hold_time():
    t = np.arange(0, 1, 0.01)
    speed = np.zeros_like(t)
    speed[20:23] = 100  # 30 ms blip: not an onset
    speed[50:90] = 100
    on, off = kin.find_onset_offset(t, speed, 0.0, kin.KinematicsParams())
    assert (on, off) == (50, 90)


@pytest.mark.parametrize("fps", [60, 40, 100])
def test_a_twitch_shorter_than_the_hold_is_no_onset_at_any_rate(fps):
    """Above the threshold for one frame less than 50 ms spans: no onset; for 50 ms: onset."""
    t = np.arange(0, 2, 1 / fps)
    frames_in_hold = int(round(0.05 * fps))  # 3 at 60 fps: samples 0..3 span 50 ms
    speed = np.zeros_like(t)
    speed[10:10 + frames_in_hold] = 100  # spans (frames_in_hold - 1) / fps < 50 ms
    speed[60:60 + frames_in_hold + 1] = 100  # spans exactly 50 ms
    on, _ = kin.find_onset_offset(t, speed, 0.0, kin.KinematicsParams())
    assert on == 60


def test_smoothness_is_amplitude_invariant_and_penalises_tremor():
    t = np.arange(0, 1, 0.001)
    smooth = np.sin(np.pi * t) ** 2
    shaky = smooth * (1 + 0.3 * np.sin(2 * np.pi * 6 * t))
    assert kin.sparc(3 * smooth, 1000.0) == pytest.approx(kin.sparc(smooth, 1000.0))
    assert -1.8 < kin.sparc(smooth, 1000.0) < -1.3
    assert kin.sparc(shaky, 1000.0) < kin.sparc(smooth, 1000.0) - 0.3
    ldlj = kin.log_dimensionless_jerk
    assert ldlj(3 * smooth, 0.001) == pytest.approx(ldlj(smooth, 0.001))
    assert ldlj(shaky, 0.001) < ldlj(smooth, 0.001) - 1


def test_out_of_order_stamps_are_sorted_not_turned_into_spikes():
    t = np.arange(0, 3, 1 / 60)
    w = reach(t)
    order = np.arange(len(t))
    order[[50, 51]] = order[[51, 50]]
    k_sorted = kin.compute(t, w, w, w)
    k_shuffled = kin.compute(t[order], w[order], w[order], w[order])
    assert np.allclose(k_sorted.wrist_speed_mm_s, k_shuffled.wrist_speed_mm_s, equal_nan=True)


def _hidden(x, t, start_s, stop_s):
    x = x.copy()
    x[(t >= start_s) & (t < stop_s)] = np.nan
    return x


@pytest.fixture
def seen_reach():
    t = np.arange(0, 3, 1 / 60)
    w = reach(t)  # onset near 0.58 s, peak speed at 1.0 s, 300 mm
    thumb = w + np.outer(100 * np.exp(-((t - 1.2) / 0.25) ** 2), [0, 1, 0]) / 2
    index = w - np.outer(100 * np.exp(-((t - 1.2) / 0.25) ** 2), [0, 1, 0]) / 2
    return t, thumb, index, w


def test_a_long_gap_around_a_peak_gives_no_metric_for_it(seen_reach):
    """A peak hidden by an occlusion is not replaced by the largest value that was seen."""
    t, thumb, index, w = seen_reach
    full = kin.trial_metrics(kin.compute(t, thumb, index, w), go_s=0.2)
    assert full["peak_aperture_mm"] == pytest.approx(100, rel=0.01)
    assert full["path_length_mm"] == pytest.approx(300, rel=0.02)

    digits_hidden = kin.trial_metrics(
        kin.compute(t, _hidden(thumb, t, 1.0, 1.35), index, w), go_s=0.2)
    assert digits_hidden["peak_aperture_mm"] is None
    assert digits_hidden["time_to_peak_aperture_s"] is None
    for name in ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "path_length_mm"):
        assert digits_hidden[name] == pytest.approx(full[name]), name

    wrist_hidden = kin.trial_metrics(
        kin.compute(t, thumb, index, _hidden(w, t, 0.85, 1.15)), go_s=0.2)
    # (the run before the gap is filtered on its own: its edge moves the onset by < 1 ms)
    assert wrist_hidden["reaction_time_s"] == pytest.approx(full["reaction_time_s"], abs=1e-3)
    # the movement may have paused or ended unseen: its window is not known
    assert all(v is None for k, v in wrist_hidden.items() if k != "reaction_time_s")


def test_a_long_gap_across_the_onset_gives_no_reaction_time(seen_reach):
    t, thumb, index, w = seen_reach
    m = kin.trial_metrics(kin.compute(t, thumb, index, _hidden(w, t, 0.5, 0.8)), go_s=0.2)
    assert all(v is None for v in m.values())


def test_sample_at_reads_the_first_sample_after_a_gap():
    t = np.arange(10) * 0.1
    x = np.arange(10.0)
    x[3] = np.nan
    got = kin.sample_at(t, x, np.array([0.25, 0.35, 0.4, 0.4 - 1e-12, 0.45]), clamp=False)
    assert np.isnan(got[0]) and np.isnan(got[1])
    assert got[2:].tolist() == pytest.approx([4.0, 4.0, 4.5])


def test_the_last_frame_keeps_its_aperture_and_speed_when_the_grid_overshoots_it():
    """The uniform grid over jittered stamps ended 0.14 ms after the last frame; that grid
    point was NaN, and the trajectory CSV's last row lost aperture and wrist speed."""
    t = np.arange(120) / 60.0
    t[-1] -= 0.0004  # the last frame stamped a little early
    wrist = np.c_[100 * t, np.zeros_like(t), np.full_like(t, 500.0)]
    thumb, index = wrist + [0, 0, 0], wrist + [0, 60.0, 0]
    k = kin.compute(t, thumb, index, wrist, kin.KinematicsParams())
    assert k.t_s[-1] > t[-1]
    last = kin.sample_at(k.t_s, k.aperture_mm, t[-1:], clamp=True)
    speed = kin.sample_at(k.t_s, k.wrist_speed_mm_s, t[-1:], clamp=True)
    assert last[0] == pytest.approx(60.0, abs=0.01) and speed[0] == pytest.approx(100, rel=0.05)
