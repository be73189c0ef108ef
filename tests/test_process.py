"""`edge-agent process`: a recorded video back into the trajectory and keypoint CSVs."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from edge_agent.avi import MjpegAviWriter
from hil_mocks.synthetic_scene import Scenario

T0_NS = 5_000_000_000_000


@pytest.fixture(scope="module")
def marker_video(tmp_path_factory):
    """A second of the synthetic reach as the recorder writes it: AVI plus frame,t_ns CSV."""
    tmp = tmp_path_factory.mktemp("process")
    scene = Scenario(n_trials=1, first_go_s=0.5)
    onset = scene.trials[0].go_s + scene.trials[0].reaction_s
    times = onset - 0.2 + np.arange(72) / 60.0
    video = MjpegAviWriter(tmp / "trial.avi", 60.0, 640, 480)
    with open(tmp / "trial.timestamps.csv", "w") as f:
        f.write("frame,t_ns\n")
        for i, t in enumerate(times):
            video.write(scene.render(t, 640, 480))
            f.write(f"{i},{T0_NS + int(round(t * 1e9))}\n")
    video.close()
    (tmp / "cam.json").write_text(json.dumps(scene.camera_calibration(640, 480)))
    return tmp, scene, times


def run_process(*args):
    return subprocess.run([sys.executable, "-m", "edge_agent", "process", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_markers_to_trajectory_and_keypoints(marker_video):
    tmp, scene, times = marker_video
    res = run_process(tmp / "trial.avi", "--detector", "color-markers", "--estimator", "marker-depth",
                      "--calibration", tmp / "cam.json", "--out", tmp / "traj.csv",
                      "--keypoints-out", tmp / "kp.csv")
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader(open(tmp / "traj.csv")))
    assert list(rows[0]) == ["frame", "t_s"] + [f"{p}_{a}_mm" for p in ("thumb_tip", "index_tip", "wrist")
                                                for a in "xyz"] + ["aperture_mm", "wrist_speed_mm_s"]
    assert len(rows) == len(times)
    # host times come from the timestamps CSV, not the container
    assert float(rows[10]["t_s"]) == pytest.approx((T0_NS + times[10] * 1e9) / 1e9, abs=1e-6)
    truth = scene.truth_points_mm(times[36])
    assert float(rows[36]["wrist_x_mm"]) == pytest.approx(truth["wrist"][0], abs=3.0)
    true_ap = np.linalg.norm(np.asarray(truth["thumb_tip"]) - truth["index_tip"])
    assert float(rows[36]["aperture_mm"]) == pytest.approx(true_ap, abs=3.0)
    assert float(rows[36]["wrist_speed_mm_s"]) > 100
    kp = list(csv.DictReader(open(tmp / "kp.csv")))
    assert list(kp[0]) == ["frame", "t_s", "name", "u_px", "v_px", "confidence"]
    assert {r["name"] for r in kp} == {"thumb_tip", "index_tip", "wrist", "dorsum_1", "dorsum_2"}
    assert len(kp) == 5 * len(times)


def test_any_detector_writes_keypoints(tmp_path):
    from hil_mocks import photo_clip

    clip = photo_clip.build_clip(tmp_path / "clip.avi", period_s=1.0, first_go_s=0.1)
    (tmp_path / "cam.json").write_text(json.dumps(photo_clip.camera_calibration(640, 480)))
    res = run_process(clip, "--detector", "onnx-hands", "--estimator", "hand-pnp",
                      "--calibration", tmp_path / "cam.json", "--out", tmp_path / "t.csv",
                      "--keypoints-out", tmp_path / "k.csv")
    assert res.returncode == 0, res.stderr
    kp = list(csv.DictReader(open(tmp_path / "k.csv")))
    assert len({r["name"] for r in kp}) == 21 and len({r["frame"] for r in kp}) >= 57
    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert sum(1 for r in rows if r["wrist_z_mm"]) > 50


def test_incompatible_pair_is_exit_2(marker_video):
    tmp, _, _ = marker_video
    res = run_process(tmp / "trial.avi", "--detector", "color-markers", "--estimator", "hand-pnp",
                      "--out", tmp / "x.csv")
    assert res.returncode == 2
    assert "estimator 'hand-pnp' needs" in res.stderr and "'color-markers'" in res.stderr


@pytest.mark.parametrize("flag", ["--out", "--keypoints-out"])
def test_an_output_in_a_missing_folder_is_exit_2_before_processing(marker_video, flag):
    tmp, _, _ = marker_video
    outs = {"--out": tmp / "t2.csv", "--keypoints-out": tmp / "k2.csv"}
    outs[flag] = tmp / "no" / "such" / "o.csv"
    res = run_process(tmp / "trial.avi", "--detector", "color-markers", "--estimator", "marker-depth",
                      "--calibration", tmp / "cam.json", *(a for k, v in outs.items() for a in (k, v)))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip() == f"edge-agent: error: {outs[flag]}: no such directory {outs[flag].parent}"
    assert not any(p.exists() for p in outs.values())  # nothing half written


def test_the_output_folder_is_checked_before_the_input_is_opened(tmp_path):
    """The input here is no video: a check made after opening it would report that instead."""
    not_a_video = tmp_path / "notes.txt"
    not_a_video.write_text("not a video")
    res = run_process(not_a_video, "--detector", "color-markers", "--estimator", "marker-depth",
                      "--out", tmp_path / "no" / "t.csv")
    assert res.returncode == 2
    assert res.stderr.strip() == (f"edge-agent: error: {tmp_path / 'no' / 't.csv'}: no such "
                                  f"directory {tmp_path / 'no'}")


OVERWRITTEN, SAME = "is also an input of this command", "are the same file"


@pytest.mark.parametrize("outputs, message", [
    (("--out", "trial.avi"), OVERWRITTEN),
    (("--out", "trial.timestamps.csv"), OVERWRITTEN),
    (("--out", "cam.json"), OVERWRITTEN),
    (("--out", "traj2.csv", "--keypoints-out", "trial.avi"), OVERWRITTEN),
    (("--out", "same.csv", "--keypoints-out", "same.csv"), SAME),
])
def test_an_output_over_an_input_or_another_output_is_refused(marker_video, outputs, message):
    """`--out trial.avi` replaced the recorded video with the CSV, with exit 0."""
    tmp, _, _ = marker_video
    before = {p.name: p.read_bytes() for p in tmp.iterdir() if p.is_file()}
    args = [a if a.startswith("--") else tmp / a for a in outputs]
    res = run_process(tmp / "trial.avi", "--detector", "color-markers", "--estimator",
                      "marker-depth", "--calibration", tmp / "cam.json", *args)
    assert res.returncode == 2 and message in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in tmp.iterdir() if p.is_file()} == before


def test_an_estimator_needing_a_calibration_says_which_option(marker_video, tmp_path):
    tmp, _, _ = marker_video
    res = run_process(tmp / "trial.avi", "--detector", "color-markers", "--estimator",
                      "marker-depth", "--out", tmp_path / "t.csv")
    assert res.returncode == 2 and "needs --calibration" in res.stderr, res.stderr


def test_a_calibration_for_another_image_size_is_bad_input(tmp_path):
    """hand-pnp found it at the first frame and exited 1, as if the run had failed."""
    from hil_mocks import photo_clip

    clip = photo_clip.build_clip(tmp_path / "clip.avi", period_s=1.0, first_go_s=0.1)
    (tmp_path / "cam.json").write_text(json.dumps(photo_clip.camera_calibration(1280, 720)))
    res = run_process(clip, "--detector", "onnx-hands", "--estimator", "hand-pnp",
                      "--calibration", tmp_path / "cam.json", "--out", tmp_path / "t.csv")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "the calibration is for 1280×720 images" in lines[0], res.stderr


def test_a_detector_raising_any_error_is_named_in_one_line(marker_video, tmp_path, monkeypatch):
    """The recorder named it; `process` called the plugin bare and gave a traceback."""
    from click.testing import CliRunner

    import edge_agent.cli_record  # noqa: F401 - registers the commands
    from edge_agent.cli import cli
    from edge_agent_plugins import color_markers

    def broken(self, frame):
        raise ValueError("operands could not be broadcast")

    monkeypatch.setattr(color_markers.ColorMarkers, "detect", broken)
    tmp, _, _ = marker_video
    res = CliRunner().invoke(cli, ["process", str(tmp / "trial.avi"), "--detector",
                                   "color-markers", "--estimator", "marker-depth",
                                   "--calibration", str(tmp / "cam.json"),
                                   "--out", str(tmp_path / "t.csv")])
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert res.exit_code in (1, 2) and len(lines) == 1, res.output
    assert "detector 'color-markers' failed: ValueError: operands could not be broadcast" in lines[0]
