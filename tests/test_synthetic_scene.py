"""The synthetic RTG scene: exact truth, self-consistent metrics, deterministic rendering, and
the "synthetic" source's timing."""

import math
import time
from pathlib import Path

import numpy as np
import pytest

from edge_agent.kinematics import KinematicsParams
from edge_agent.plugins import default_host
from edge_agent.types import MARKER_NAMES, PluginContext, PluginError, SourceEnded
from hil_mocks.synthetic_scene import MIN_PERIOD_S, Scenario, min_jerk, min_jerk_threshold_fraction


@pytest.fixture(scope="module")
def scene():
    return Scenario(n_trials=3, seed=7)


def test_trials_vary_within_the_study_ranges(scene):
    for tr in scene.trials:
        assert 0.25 <= tr.reaction_s <= 0.40 and 250 <= tr.reach_mm <= 320
        assert 0.8 <= tr.movement_s <= 1.1 and 70 <= tr.peak_aperture_mm <= 100
        assert 0.60 <= tr.peak_aperture_frac <= 0.75
        assert tr.end_s < tr.go_s + scene.period_s
    assert len({round(tr.reach_mm, 6) for tr in scene.trials}) == 3
    assert scene.go_times_s == pytest.approx([1.5, 9.5, 17.5])
    assert Scenario(seed=7).trials[:3] == scene.trials  # seeded: the same plan again


def test_truth_is_in_the_camera_frame_and_keeps_the_glove_geometry(scene):
    t = np.linspace(0, scene.end_s, 4001)
    p = scene.truth_points_mm(t)
    assert set(p) == set(MARKER_NAMES)
    spacing = np.linalg.norm(p["dorsum_1"] - p["dorsum_2"], axis=1)
    assert spacing == pytest.approx(np.full_like(spacing, 40.0), abs=1e-9)
    for name in MARKER_NAMES:
        assert 400 < p[name][:, 2].min() and p[name][:, 2].max() < 600  # depth (mm)
    # the wrist ball is nearer to dorsum_1 than to dorsum_2: the detector names them so
    d1 = np.linalg.norm(p["dorsum_1"] - p["wrist"], axis=1)
    d2 = np.linalg.norm(p["dorsum_2"] - p["wrist"], axis=1)
    assert np.all(d1 + 20 < d2)
    ap = np.linalg.norm(p["thumb_tip"] - p["index_tip"], axis=1)
    assert ap.min() >= scene.rest_aperture_mm - 1e-9 and ap.max() <= 100 + 1e-9
    # camera frame: the reach goes along +x in the image (x right), the camera looks down
    tr = scene.trials[0]
    start, end = scene.truth_points_mm(tr.onset_s), scene.truth_points_mm(tr.onset_s + tr.movement_s)
    assert end["wrist"][0] - start["wrist"][0] > 0.9 * tr.reach_mm


def test_velocity_is_the_exact_derivative_of_position(scene):
    t = np.random.default_rng(3).uniform(0, scene.end_s, 500)
    h = 1e-5
    for name in MARKER_NAMES:
        num = (scene.truth_points_mm(t + h)[name] - scene.truth_points_mm(t - h)[name]) / (2 * h)
        assert np.abs(scene.truth_velocity_mm_s(t, name) - num).max() < 1e-4
    assert scene.truth_velocity_mm_s(2.0, "wrist").shape == (3,)
    with pytest.raises(KeyError):
        scene.truth_velocity_mm_s(2.0, "elbow")


def test_hand_is_still_before_onset_and_between_trials(scene):
    for tr in scene.trials:
        rest = np.concatenate([np.linspace(tr.go_s - 1.0, tr.onset_s, 50),
                               np.linspace(tr.end_s, tr.go_s + scene.period_s, 50)])
        for name in MARKER_NAMES:
            assert np.abs(scene.truth_velocity_mm_s(rest, name)).max() < 1e-9


def test_truth_metrics_match_the_minimum_jerk_reach(scene):
    params = KinematicsParams()
    for i, tr in enumerate(scene.trials):
        m = scene.truth_metrics(i, params)
        tau = min_jerk_threshold_fraction(params.onset_speed_mm_s, tr.reach_mm, tr.movement_s)
        assert m["peak_speed_mm_s"] == pytest.approx(tr.analytic_peak_speed_mm_s, rel=0.002)
        assert m["reaction_time_s"] == pytest.approx(tr.reaction_s + tau * tr.movement_s, abs=0.002)
        assert m["movement_time_s"] == pytest.approx(tr.movement_s * (1 - 2 * tau), abs=0.003)
        assert m["peak_aperture_mm"] == pytest.approx(tr.peak_aperture_mm, rel=0.005)
        assert m["time_to_peak_speed_pct"] == pytest.approx(50.0, abs=0.5)
        covered = tr.reach_mm * (1 - 2 * float(min_jerk(np.array(tau))[0]))  # onset → offset
        assert m["path_length_mm"] == pytest.approx(covered, rel=0.005)


def test_intrinsics_and_calibration_json(scene):
    k = scene.intrinsics(640, 480)
    assert 2 * math.degrees(math.atan(320 / k[0, 0])) == pytest.approx(60.0)
    assert (k[0, 2], k[1, 2]) == (319.5, 239.5)  # pixel (0,0) is the centre of the first pixel
    cal = scene.camera_calibration(1280, 720)
    assert cal["image_size"] == [1280, 720] and len(cal["dist"]) == 5
    t = np.array(cal["T_table_cam"])
    assert np.allclose(t @ scene.T_cam_table, np.eye(4))
    # the camera looks down: its optical axis points towards the table (−z of the table)
    assert t[2, 2] < -0.95


def test_outline_is_the_exact_sphere_image(scene):
    t = scene.trials[0].onset_s + 0.5
    for name, o in scene.outlines_px(t, 1280, 720).items():
        c = scene.truth_points_mm(t)[name]
        f = scene.intrinsics(1280, 720)[0, 0]
        alpha = math.asin(scene.ball_diameter_mm / 2 / np.linalg.norm(c))
        assert o.semi_minor_px <= o.radius_px <= o.semi_major_px
        # on-axis limit: radius ≈ f·tan(α); off-axis the outline is a little larger
        assert o.semi_minor_px == pytest.approx(f * math.tan(alpha), rel=0.05)
        assert o.centre_u_px != pytest.approx(o.proj_u_px, abs=1e-6)


def test_render_is_deterministic_for_a_seed_and_shows_the_balls(scene):
    t = scene.trials[0].onset_s + 0.4
    a, b = scene.render(t, 640, 480), scene.render(t, 640, 480)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    other = Scenario(n_trials=3, seed=8).render(t, 640, 480)
    assert not np.array_equal(a, other)
    assert not np.array_equal(a, scene.render(t + 1 / 60, 640, 480))  # noise changes per frame
    for name, o in scene.outlines_px(t, 640, 480).items():
        pix = a[int(round(o.centre_v_px)), int(round(o.centre_u_px))].astype(int)
        assert pix.max() - pix.min() > 80, name  # a saturated ball colour, not the grey table
    empty = scene.render(t, 640, 480, hidden=MARKER_NAMES, draw_hand=False)
    assert empty.std(axis=2).mean() < 6  # the bare table is grey


def test_render_is_fast_enough():
    scene = Scenario(n_trials=1)
    scene.render(0.0, 640, 480)
    t0 = time.process_time()
    for i in range(60):
        scene.render(1.9 + i / 60, 640, 480)
    fps = 60 / (time.process_time() - t0)
    assert fps > 150  # target 300 fps on one core; loose here because CI machines are shared


def test_scenario_rejects_a_period_shorter_than_a_trial():
    with pytest.raises(ValueError, match="period_s"):
        Scenario(period_s=MIN_PERIOD_S - 0.1)


# -- the "synthetic" source -----------------------------------------------------------------


@pytest.fixture(scope="module")
def provider():
    return default_host().get("source", "synthetic")


def ctx():
    return PluginContext(config_dir=Path("."), data_dir=Path("."))


def test_source_free_running_timestamps_truth_and_end(provider):
    src = provider.create({"trials": 1, "period_s": 6.0, "first_go_s": 0.5, "fps": 30,
                           "width": 96, "height": 64, "realtime": False,
                           "start_ns": 5_000_000_000}, ctx())
    src.open()
    frames = []
    with pytest.raises(SourceEnded):
        while True:
            frames.append(src.read(0.1))
    assert len(frames) == 6.5 * 30
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert all(f.t_ns == 5_000_000_000 + round(f.seq * 1e9 / 30) for f in frames)
    f = frames[40]
    assert f.truth["t_scene_s"] == pytest.approx(40 / 30)
    want = src.scenario.truth_points_mm(40 / 30)
    assert np.allclose(f.truth["points_mm"]["wrist"], want["wrist"])
    assert f.image.shape == (64, 96, 3)
    assert src.go_times_ns() == [5_500_000_000]
    health = src.health()
    assert health.n_frames == len(frames) and health.n_dropped == 0
    assert health.fps == pytest.approx(30)  # from the stamps, as every source's ArrivalMeter
    assert health.last_frame_age_s is not None and 0 <= health.last_frame_age_s < 5
    assert src.info()["fps"] == 30


def test_source_realtime_paces_frames_without_busy_waiting(provider):
    src = provider.create({"fps": 60, "width": 160, "height": 120, "trials": 1}, ctx())
    src.open()
    cpu0, wall0 = time.process_time(), time.monotonic()
    ts, late_ns = [], []
    for _ in range(30):
        f = src.read(1.0)
        late_ns.append(time.monotonic_ns() - f.t_ns)
        ts.append(f.t_ns)
    wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
    # stamped with the arrival (due) time, never handed out before it
    assert ts == [src.start_ns + round(k * 1e9 / 60) for k in range(30)]
    assert min(late_ns) >= 0
    gaps = np.diff(ts) / 1e6
    assert np.median(gaps) == pytest.approx(1000 / 60, abs=1.5)
    assert ts[0] - src.start_ns < 10_000_000  # the first frame is due at open() and on time
    assert wall == pytest.approx(29 / 60, abs=0.15)
    assert cpu < 0.6 * wall  # sleeps between frames instead of spinning
    assert src.go_times_ns()[0] == src.start_ns + 1_500_000_000


def test_source_returns_none_before_the_first_frame_and_drops_when_behind(provider):
    start = time.monotonic_ns() + 300_000_000  # scene t=0 in 0.3 s, as the demo schedules it
    src = provider.create({"fps": 50, "width": 64, "height": 48, "trials": 1, "start_ns": start}, ctx())
    src.open()
    assert src.read(0.05) is None
    first = src.read(1.0)
    assert first.seq == 0 and first.t_ns >= start
    time.sleep(0.3)  # 15 frame periods without reading: only the driver's queue survives
    nxt = src.read(1.0)
    assert nxt.seq > 5 and src.health().n_dropped == nxt.seq - 1
    # it had been waiting in the queue: stamped when it arrived, not when it was read
    assert nxt.t_ns == src.start_ns + round(nxt.seq * 1e9 / 50)


def test_source_bad_options_are_plugin_errors(provider):
    with pytest.raises(PluginError, match="period_s"):
        provider.create({"period_s": 2.0}, ctx())
    with pytest.raises(PluginError, match="fps"):
        provider.create({"fps": 0}, ctx())
