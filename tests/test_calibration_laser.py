"""Laser-pointer calibration (DESIGN §10) on the seed chapter's simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_agent.calibration import base_transform, camera_to_base, points3d_to_base
from edge_agent.calibration import laser as L
from edge_agent.calibration import laser_sim as sim
from edge_agent.types import Point3D, Points3D

PP = sim.SEED_PRINCIPAL_POINT


def _samples(n_planes, noise_px=0.0, seed=1, truth=None):
    truth = sim.seed_truth(n_planes) if truth is None else truth
    samples, _ = sim.generate_samples(truth, n_planes, sim.ORIENTATIONS[n_planes],
                                      np.random.default_rng(seed), noise_px)
    return truth, samples


def _assert_params_close(x, truth, rel=1e-6):
    # relative error per parameter; parameters that are zero in truth compared absolutely
    scale = np.where(np.abs(truth) > 1e-9, np.abs(truth), 1.0)
    worst = int(np.argmax(np.abs(x - truth) / scale))
    name = L.PARAM_NAMES[worst] if worst < L.N_BASE else f"plane value {worst - L.N_BASE}"
    assert np.all(np.abs(x - truth) <= rel * scale), (name, x[worst], truth[worst])


@pytest.mark.parametrize("n_planes", [1, 2])
def test_noise_free_closed_form_and_refinement_are_exact(n_planes):
    truth, samples = _samples(n_planes)
    assert len(samples) == sim.N_SAMPLES
    pp = PP if n_planes == 1 else None
    _assert_params_close(L.closed_form(samples, sim.IMAGE_SIZE, principal_point=PP), truth)
    result = L.calibrate(samples, sim.IMAGE_SIZE, principal_point=pp)
    _assert_params_close(result.initial, truth)
    _assert_params_close(result.refined, truth)
    assert result.rms_px < 1e-6
    assert result.elapsed_s < 1.0


def test_distortion_is_recovered_when_asked():
    truth = sim.seed_truth(2)
    truth[5:9] = [-0.2, 0.08, 0.002, -0.001]
    _, samples = _samples(2, truth=truth, seed=3)
    result = L.calibrate(samples, sim.IMAGE_SIZE, distortion="full")
    _assert_params_close(result.refined, truth)
    plain = L.calibrate(samples, sim.IMAGE_SIZE, distortion="none")
    assert plain.rms_px > 1.0  # the pinhole model cannot explain this data
    assert [f["name"] for f in plain.fixed] == ["k1", "k2", "p1", "p2"]


def test_single_plane_fixes_principal_point_and_skew_and_says_so():
    _, samples = _samples(1, noise_px=0.5)
    doc = L.calibrate(samples, (640, 480)).to_json()
    fixed = {f["name"]: f for f in doc["fixed"]}
    assert set(fixed) == {"u0", "v0", "alpha_c", "k1", "k2", "p1", "p2"}
    assert fixed["u0"]["value"] == pytest.approx(319.5)  # pixel centres: (w - 1) / 2
    assert "one plane" in fixed["u0"]["reason"]
    assert doc["refined"]["u0"] == pytest.approx(319.5)
    assert doc["sigma"]["u0"] == 0.0 and doc["sigma"]["alpha_c"] == 0.0
    assert doc["sigma"]["fu"] > 0


def test_result_json_has_the_contract_keys():
    truth, samples = _samples(2, noise_px=0.5)
    doc = L.calibrate(samples, sim.IMAGE_SIZE).to_json()
    for key in ("initial", "refined", "sigma", "rms_px", "n_samples", "fixed"):
        assert key in doc
    for p in (doc["initial"], doc["refined"], doc["sigma"]):
        for key in ("fu", "fv", "alpha_c", "u0", "v0", "dist", "R_BC", "cam_euler_deg",
                    "cam_t_mm", "laser_dir_E", "laser_o_mm", "planes_a_mm"):
            assert key in p
        assert len(p["dist"]) == 4 and np.shape(p["R_BC"]) == (3, 3)
        assert np.shape(p["planes_a_mm"]) == (2, 3)
    assert doc["n_samples"] == 80
    # against the simulated truth (0.5 px noise; errors here are 0.3 mm, 0.17°, 1.4 mm): the
    # laser origin within 1 mm, the camera angles and rotation within 0.5°, its centre 5 mm
    r = doc["refined"]
    assert np.allclose(r["laser_o_mm"], [0.0, truth[L.I_OY], truth[L.I_OZ]], atol=1.0)
    assert np.allclose(r["cam_euler_deg"], np.degrees(truth[L.I_EULER]), atol=0.5)
    R_true = L.rot_zyx(*truth[L.I_EULER])
    T = np.asarray(doc["T_base_cam"])
    for R in (np.asarray(r["R_BC"]), T[:3, :3]):
        assert math.degrees(L.rotation_angle(R_true.T @ R)) < 0.5
    assert np.allclose(T[:3, 3], truth[L.I_T], atol=5.0)


def test_mirror_solution_is_rejected_and_a_second_start_recovers():
    truth, samples = _samples(2, noise_px=0.5, seed=4)
    # camera turned half a turn about its optical axis with negated focal lengths projects
    # exactly the same pixels: the mirror solution
    mirror = truth.copy()
    mirror[L.I_EULER] = L.euler_zyx(L.rot_zyx(*truth[L.I_EULER]) @ np.diag([-1.0, -1.0, 1.0]))
    mirror[[L.I_FU, L.I_FV]] *= -1
    assert L.rms_error(samples, mirror) == pytest.approx(L.rms_error(samples, truth))
    assert "mirror" in L.check_solution(samples, mirror)
    result = L.calibrate(samples, sim.IMAGE_SIZE, initial=mirror)
    assert result.starts[0]["rejected"] and "mirror" in result.starts[0]["rejected"]
    assert len(result.starts) == 2 and result.starts[1]["rejected"] is None
    assert result.refined[L.I_FU] == pytest.approx(550, rel=0.01)
    assert L.check_solution(samples, result.refined) is None


def test_points_behind_the_camera_are_rejected():
    truth, samples = _samples(2)
    behind = truth.copy()
    behind[L.I_T] = truth[L.I_T] + 2000 * L.rot_zyx(*truth[L.I_EULER])[:, 2]
    assert "behind the camera" in L.check_solution(samples, behind)


def test_beam_sense_is_reported_with_the_spot_ahead():
    truth, samples = _samples(2)
    reversed_beam = truth.copy()
    reversed_beam[L.I_LTH] += math.pi
    reversed_beam[L.I_LPH] = math.pi - truth[L.I_LPH]
    # the same line: identical pixels
    assert L.rms_error(samples, reversed_beam) < 1e-9
    result = L.calibrate(samples, sim.IMAGE_SIZE, initial=reversed_beam)
    assert np.allclose(L.laser_direction(*result.refined[[L.I_LTH, L.I_LPH]]),
                       L.laser_direction(truth[L.I_LTH], truth[L.I_LPH]), atol=1e-8)


def test_too_few_orientations_is_a_clear_error():
    _, samples = _samples(2)
    keep = samples.group != 1
    for g in (2, 3):
        keep &= samples.group != g
    cut = L.LaserSamples(samples.R_BE[keep], samples.p_BE_mm[keep], samples.uv_px[keep],
                         samples.plane[keep], samples.group[keep])
    with pytest.raises(L.LaserCalibrationError, match="plane 1 has fewer than two"):
        L.calibrate(cut, sim.IMAGE_SIZE)


def test_samples_csv_round_trip_and_group_inference(tmp_path):
    truth, samples = _samples(2, noise_px=0.3)
    path = tmp_path / "samples.csv"
    L.write_samples_csv(path, samples)
    back = L.read_samples_csv(path)
    assert np.allclose(back.R_BE, samples.R_BE, atol=1e-8)
    assert np.allclose(back.uv_px, samples.uv_px, atol=1e-4)
    assert list(back.group) == list(samples.group) and list(back.plane) == list(samples.plane)
    # without the group column the groups come from the poses
    lines = path.read_text().splitlines()
    blanked = [lines[0]] + [",".join(c if i != 2 else "" for i, c in enumerate(ln.split(",")))
                            for ln in lines[1:]]
    path.write_text("\n".join(blanked) + "\n")
    assert list(L.read_samples_csv(path).group) == list(samples.group)


@pytest.mark.parametrize("mutate, message", [
    (lambda rows: rows.__setitem__(3, rows[3].replace(rows[3].split(",")[3], "abc", 1)),
     "line 4: column 'px': not a number"),
    (lambda rows: rows.__setitem__(2, ",".join(rows[2].split(",")[:-2])), "line 3: expected 21"),
    (lambda rows: rows.__setitem__(0, rows[0].replace(",v", ",vv")), "line 1: missing column"),
    (lambda rows: rows.__setitem__(5, ",".join(
        c if not 10 <= i <= 18 else ("2" if i == 10 else "0") for i, c in
        enumerate(rows[5].split(",")))), "line 6: r11..r33 is not a rotation"),
    (lambda rows: rows.__setitem__(slice(None), [rows[0] + ",u"] + [r + ",1" for r in rows[1:]]),
     "line 1: column 'u' appears 2 times"),
    (lambda rows: rows.__setitem__(10, '"' + rows[10]), r"lines 11-81: expected 21"),
    (lambda rows: rows.__setitem__(8, "x" * 200_000 + rows[8]),
     "line 9: field larger than field limit"),
])
def test_malformed_csv_names_the_line(tmp_path, mutate, message):
    _, samples = _samples(1)
    path = tmp_path / "s.csv"
    L.write_samples_csv(path, samples)
    rows = path.read_text().splitlines()
    mutate(rows)
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(L.SamplesFileError, match=message):
        L.read_samples_csv(path)


def test_text_encodings(tmp_path):
    _, samples = _samples(1)
    path = tmp_path / "s.csv"
    L.write_samples_csv(path, samples)
    data = path.read_bytes()
    path.write_bytes(b"\xef\xbb\xbf" + data)  # a spreadsheet's UTF-8 byte-order mark
    assert np.allclose(L.read_samples_csv(path).uv_px, samples.uv_px, atol=1e-4)
    path.write_bytes(b"\xef\xbb\xbf" + data.replace(b"\n3,", b"\ncaf\xe9,", 1))  # Latin-1
    with pytest.raises(L.SamplesFileError, match=r"line 5: not UTF-8 text \(byte 0xE9\)"):
        L.read_samples_csv(path)


def test_spots_must_lie_in_the_image(tmp_path):
    _, samples = _samples(1)
    first = int(np.flatnonzero(np.any(samples.uv_px > [319.5, 239.5], axis=1))[0])
    with pytest.raises(L.LaserCalibrationError, match=f"sample {first}: spot .* 320x240 image"):
        L.calibrate(samples, (320, 240))
    path = tmp_path / "s.csv"
    L.write_samples_csv(path, samples)
    with pytest.raises(L.SamplesFileError, match=f"line {first + 2}: spot .* 320x240 image"):
        L.read_samples_csv(path, (320, 240))
    assert len(L.read_samples_csv(path, (640, 480))) == len(samples)
    assert L.spot_outside((-0.5, 479.5), (640, 480)) is None
    assert L.spot_outside((639.5, -0.5), (640, 480)) is None
    assert "outside the 640x480 image" in L.spot_outside((639.6, 10.0), (640, 480))
    assert L.spot_outside((10.0, -0.6), (640, 480))


def _two_planes(a2_mm, seed=2, noise_px=0.5, **labels):
    truth = sim.seed_truth(2)
    truth[L.I_PLANES + 3:] = a2_mm
    samples, _ = sim.generate_samples(truth, 2, 4, np.random.default_rng(seed), noise_px)
    return L.LaserSamples(samples.R_BE, samples.p_BE_mm, samples.uv_px, samples.plane,
                          samples.group, **labels)


def test_coplanar_planes_are_named_before_the_dlt():
    a1 = np.asarray(sim.SEED_PLANES_MM[0])
    for seed in range(4):  # the old closed form failed here with misleading reasons
        with pytest.raises(L.LaserCalibrationError,
                           match=r"planes 1 and 2 are \(nearly\) one plane: their spots lie"):
            L.calibrate(_two_planes(a1, seed), sim.IMAGE_SIZE)
    with pytest.raises(L.LaserCalibrationError, match="planes 3 and 7 are"):
        L.calibrate(_two_planes(a1, plane_labels=[3, 7]), sim.IMAGE_SIZE)
    # parallel planes 40 mm apart have depth enough
    result = L.calibrate(_two_planes(a1 * (1 + 40 / np.linalg.norm(a1)), plane_labels=[3, 7]),
                         sim.IMAGE_SIZE)
    assert result.refined[L.I_FU] == pytest.approx(550, rel=0.03)
    assert result.to_json()["plane_labels"] == [3, 7]


def test_degenerate_groups_name_the_group():
    _, samples = _samples(1)
    samples.uv_px[samples.group == 2] = [100.0, 100.0]
    first = int(np.flatnonzero(samples.group == 2)[0])
    with pytest.raises(L.LaserCalibrationError,
                       match=f"orientation group of sample {first}: the spots all coincide"):
        L.calibrate(samples, sim.IMAGE_SIZE)



def test_a_plane_lit_by_one_beam_direction_is_named():
    """All groups of plane 1 held the tool the same way: the beams are parallel, so its spots
    cannot be triangulated (this was reported as spots on one line)."""
    truth = sim.seed_truth(2)
    samples, _ = sim.generate_samples(truth, 2, 4, np.random.default_rng(2), 0.3)
    on_plane = samples.plane == 0
    samples.R_BE[on_plane] = samples.R_BE[np.flatnonzero(on_plane)[0]]
    samples.uv_px[on_plane] = L.project(truth, samples.R_BE[on_plane],
                                        samples.p_BE_mm[on_plane], samples.plane[on_plane], 2)[0]
    with pytest.raises(L.LaserCalibrationError,
                       match=r"plane 1: its orientation groups point the beam the same way"):
        L.calibrate(samples, sim.IMAGE_SIZE)

def test_quaternion_and_matrix_must_agree(tmp_path):
    _, samples = _samples(1)
    path = tmp_path / "s.csv"
    L.write_samples_csv(path, samples)
    rows = path.read_text().splitlines()
    cells = rows[1].split(",")
    cells[6:10] = ["1", "0", "0", "0"]  # identity quaternion, matrix unchanged
    rows[1] = ",".join(cells)
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(L.SamplesFileError, match="line 2: quaternion and matrix disagree"):
        L.read_samples_csv(path)


def test_quaternion_conversions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(L.matrix_to_quat(L.quat_to_matrix(q)), q, atol=1e-12)
        R = L.rot_zyx(*rng.uniform(-1.5, 1.5, 3))
        assert np.allclose(L.rot_zyx(*L.euler_zyx(R)), R)


def test_camera_points_into_the_base_frame():
    truth, samples = _samples(2, noise_px=0.0)
    doc = L.calibrate(samples, sim.IMAGE_SIZE).to_json()
    T = base_transform(doc)
    assert np.allclose(T, base_transform({"refined": doc["refined"]}))
    # a spot seen by the camera lands where the laser model puts it in the tool base
    X_B, _ = L.spot_points(truth, samples.R_BE, samples.p_BE_mm, samples.plane, 2)
    R_BC, t_BC = L.rot_zyx(*truth[L.I_EULER]), truth[L.I_T]
    X_C = (X_B - t_BC) @ R_BC
    assert np.allclose(camera_to_base(X_C, T), X_B, atol=1e-6)
    pts = Points3D(t_ns=5, seq=1, points={"wrist": Point3D("wrist", *X_C[0], quality=0.7)})
    moved = points3d_to_base(pts, T)
    assert np.allclose(moved.points["wrist"].as_array(), X_B[0], atol=1e-6)
    assert moved.points["wrist"].quality == 0.7 and moved.t_ns == 5
    with pytest.raises(ValueError, match="not a laser calibration"):
        base_transform({"K": []})


@pytest.mark.slow
def test_accuracy_and_sigmas_over_100_trials_at_1px():
    for n_planes, limit_pct in ((1, 0.8), (2, 0.6)):
        stats = sim.run_trials(n_planes, 1.0, 100, seed=0)
        assert stats.failures == 0
        assert stats.refined["fu"] <= limit_pct, stats.as_dict()
        assert stats.refined["fu"] < stats.closed_form["fu"]
        assert len(stats.sigma_ratio) == (15 if n_planes == 1 else 21)
        for name, ratio in stats.sigma_ratio.items():
            assert 1 / 1.5 <= ratio <= 1.5, (name, stats.as_dict())
        assert stats.max_time_s < 1.0
