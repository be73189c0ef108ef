"""`edge-agent calibrate ...` end to end: files in, contract JSON out, exit codes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import board_render as br
from edge_agent import cli as cli_mod
from edge_agent import cli_calibrate  # noqa: F401  (registers the calibrate group)
from edge_agent.calibration import laser as L
from edge_agent.calibration import laser_sim as sim
from edge_agent.calibration.board import BoardSpec
from edge_agent.cli import cli
from edge_agent.plugins import PluginHost
from edge_agent.store import Store


def run(*args):
    return CliRunner().invoke(cli, list(map(str, args)))


def _fail_line(res):
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("edge-agent: error: "), res.output
    return lines[0]


@pytest.fixture(scope="module")
def board_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("board")
    renderer = br.Renderer(BoardSpec(9, 6, 25.0))
    rng = np.random.default_rng(3)
    for i, pose in enumerate(renderer.poses(12, rng)):
        cv2.imwrite(str(d / f"view_{i:02d}.png"), renderer.render(*pose, rng=rng))
    cv2.imwrite(str(d / "view_blur.png"), renderer.render(*renderer.poses(1, rng)[0],
                                                          blur_sigma=3.5))
    cv2.imwrite(str(d / "empty.png"), np.full((480, 640, 3), 128, np.uint8))
    table = d / "table"
    table.mkdir()
    cv2.imwrite(str(table / "table.png"), renderer.render(np.array([2.6, 0.1, 0.05]),
                                                          np.array([-100.0, -60.0, 600.0])))
    return d


def test_chessboard_from_images_writes_the_camera_json(board_dir, tmp_path):
    out, db = tmp_path / "cam.json", tmp_path / "s.db"
    res = run("calibrate", "chessboard", "--images", board_dir / "*.png", "--pattern", "9x6",
              "--square-mm", 25, "--out", out, "--table-image", board_dir / "table" / "table.png",
              "--db", db)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    for key in ("image_size", "K", "dist", "rms_px", "per_view_rms_px", "T_table_cam",
                "coverage", "rejected", "warnings"):
        assert key in doc
    K = np.asarray(doc["K"])
    assert K[0, 0] == pytest.approx(br.K_TRUE[0, 0], rel=0.003)
    reasons = {r["image"].rsplit("/", 1)[-1]: r["reason"] for r in doc["rejected"]}
    assert reasons["view_blur.png"].startswith("blur")
    assert reasons["empty.png"] == "board not found"
    assert len(doc["per_view_rms_px"]) == 12 and np.shape(doc["T_table_cam"]) == (4, 4)
    assert "view_blur.png: blur" in res.output
    with Store(db) as store:
        assert store.latest_calibration("camera")["K"] == doc["K"]


def test_chessboard_bad_input_is_one_clear_line(board_dir, tmp_path):
    out = tmp_path / "c.json"
    line = _fail_line(run("calibrate", "chessboard", "--images", tmp_path / "none*.png",
                          "--pattern", "9x6", "--square-mm", 25, "--out", out))
    assert "no files match" in line
    line = _fail_line(run("calibrate", "chessboard", "--images", board_dir / "empty.png",
                          "--pattern", "9x6", "--square-mm", 25, "--out", out))
    assert "board not found in any of the 1 images" in line
    line = _fail_line(run("calibrate", "chessboard", "--images", board_dir / "*.png",
                          "--pattern", "9by6", "--square-mm", 25, "--out", out))
    assert "--pattern '9by6'" in line
    line = _fail_line(run("calibrate", "chessboard", "--images", board_dir / "view_0[01].png",
                          "--pattern", "8x6", "--square-mm", 25, "--out", out))
    assert "board not found" in line
    assert not out.exists()


@pytest.fixture
def board_host():
    host = PluginHost(strict=True)
    host.add(br, name="board-render", origin="tests")
    cli_mod.set_host(host)
    yield host
    cli_mod.set_host(None)


def test_chessboard_from_a_live_source_stops_at_good_coverage(board_host, tmp_path):
    out, saved = tmp_path / "live.json", tmp_path / "views"
    res = run("calibrate", "chessboard", "--source", "board-camera", "--pattern", "9x6",
              "--square-mm", 25, "--out", out, "--views", 8, "--min-coverage", 0.3,
              "--save-dir", saved)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert len(doc["views"]) == 8 and doc["coverage"] >= 0.3
    assert sorted(p.name for p in saved.glob("*.png")) == sorted(
        p.rsplit("/", 1)[-1] for p in doc["views"])
    K = np.asarray(doc["K"])
    assert K[0, 0] == pytest.approx(br.K_TRUE[0, 0], rel=0.01)


def test_chessboard_unknown_source_is_a_usage_error(board_host, tmp_path):
    line = _fail_line(run("calibrate", "chessboard", "--source", "nope", "--pattern", "9x6",
                          "--square-mm", 25, "--out", tmp_path / "x.json"))
    assert "unknown source 'nope'" in line and "board-camera" in line


@pytest.fixture(scope="module")
def samples_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("laser") / "samples.csv"
    samples, _ = sim.generate_samples(sim.seed_truth(2), 2, 4, np.random.default_rng(2), 0.5)
    L.write_samples_csv(path, samples)
    return path


def test_laser_writes_the_contract_json_and_stores_it(samples_csv, tmp_path):
    out, db = tmp_path / "laser.json", tmp_path / "s.db"
    res = run("calibrate", "laser", samples_csv, "--image-size", "640x480", "--out", out,
              "--db", db)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert set(doc) >= {"initial", "refined", "sigma", "rms_px", "n_samples", "fixed",
                        "T_base_cam"}
    assert doc["refined"]["fu"] == pytest.approx(550, rel=0.02)
    assert "reprojection RMS" in res.output
    with Store(db) as store:
        assert store.latest_calibration("laser")["T_base_cam"] == doc["T_base_cam"]
    res = run("calibrate", "laser", samples_csv, "--image-size", "640x480", "--out", out,
              "--principal-point", "320,240", "--distortion", "radial", "--json")
    doc = json.loads(res.output)
    assert {f["name"] for f in doc["fixed"]} == {"u0", "v0", "alpha_c", "p1", "p2"}
    assert doc["refined"]["u0"] == 320.0


def test_laser_bad_input_names_the_line(samples_csv, tmp_path):
    rows = samples_csv.read_text().splitlines()
    rows[7] = rows[7].replace(rows[7].split(",")[-1], "x")
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows) + "\n")
    line = _fail_line(run("calibrate", "laser", bad, "--image-size", "640x480",
                          "--out", tmp_path / "r.json"))
    assert "line 8" in line and "'v'" in line
    line = _fail_line(run("calibrate", "laser", samples_csv, "--image-size", "640",
                          "--out", tmp_path / "r.json"))
    assert "--image-size" in line
    line = _fail_line(run("calibrate", "laser", tmp_path / "missing.csv", "--image-size",
                          "640x480", "--out", tmp_path / "r.json"))
    assert "cannot read" in line
    assert not (tmp_path / "r.json").exists()



def test_calibration_outputs_must_not_replace_an_input_or_sit_under_a_file(board_dir,
                                                                          samples_csv,
                                                                          tmp_path):
    """A file in the output's path was an OSError traceback; an output over an input wiped
    it."""
    before = samples_csv.read_bytes()
    line = _fail_line(run("calibrate", "laser", samples_csv, "--image-size", "640x480",
                          "--out", samples_csv))
    assert "would be overwritten" in line and samples_csv.read_bytes() == before
    image = board_dir / "view_00.png"
    pixels = image.read_bytes()
    line = _fail_line(run("calibrate", "chessboard", "--images", board_dir / "view_0*.png",
                          "--pattern", "9x6", "--square-mm", 25, "--out", image))
    assert "would be overwritten" in line and image.read_bytes() == pixels
    (tmp_path / "afile").write_text("x")
    line = _fail_line(run("calibrate", "laser", samples_csv, "--image-size", "640x480",
                          "--out", tmp_path / "afile" / "r.json"))
    assert "is a file, not a directory" in line
    res = run("calibrate", "laser", samples_csv, "--image-size", "640x480",
              "--out", tmp_path / "new" / "folder" / "r.json")
    assert res.exit_code == 0 and (tmp_path / "new" / "folder" / "r.json").is_file()

def test_laser_simulate_prints_the_table(tmp_path):
    res = run("calibrate", "laser-simulate", "--trials", 2, "--noise", "0,1", "--json")
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)
    assert [(r["planes"], r["noise_px"]) for r in rows] == [(1, 0.0), (1, 1.0), (2, 0.0), (2, 1.0)]
    assert rows[0]["refined_pct"]["fu"] < 1e-6 and rows[1]["refined_pct"]["fu"] > 0
    res = run("calibrate", "laser-simulate", "--trials", 1, "--noise", "1", "--planes", "2")
    assert res.exit_code == 0 and "refined: fu" in res.stdout
    assert "--planes" in _fail_line(run("calibrate", "laser-simulate", "--planes", "3"))


@pytest.fixture
def rig_host():
    from edge_agent_plugins import laser_spot
    from hil_mocks.laser_rig import LaserRig

    rig = LaserRig(n_planes=1, orientations_per_plane=3, hold_s=0.12, hold_frames=8, move_s=0.04,
                   seed=5)
    host = PluginHost(strict=True)
    host.add(laser_spot, name="laser-spot")
    host.add(rig.plugin(), name="laser-rig", origin="hil_mocks")
    cli_mod.set_host(host)
    yield rig
    cli_mod.set_host(None)


def _rig_config(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[source]\nplugin = "laser-rig-camera"\n\n[[tracker]]\n'
                   'plugin = "laser-rig-em"\nsensor = "laser"\n\n[detector]\n'
                   'plugin = "laser-spot"\nmax_radius_px = 8\n')
    return cfg


def test_laser_collect_records_the_protocol_from_a_simulated_rig(rig_host, tmp_path):
    from hil_mocks.laser_rig import spot_error_px

    out = tmp_path / "samples.csv"
    res = run("calibrate", "laser-collect", "--config", _rig_config(tmp_path), "--out", out,
              "--orientations", 3, "--planes", 1, "--non-interactive", "--rest-s", 0.08,
              "--step-timeout-s", 5)
    assert res.exit_code == 0, res.output
    assert "translate without turning along direction 3 of 3, position 3 of 3" in res.stderr
    samples = L.read_samples_csv(out)
    assert len(samples) == 30 and list(np.bincount(samples.group)) == [10, 10, 10]
    assert np.max(spot_error_px(rig_host, samples)) < 0.3
    assert "--image-size 640x480" in res.stdout
    cal = L.calibrate(samples, (640, 480), principal_point=sim.SEED_PRINCIPAL_POINT)
    assert cal.refined[L.I_FU] == pytest.approx(550, rel=0.01)


def test_laser_collect_interactive_keeps_samples_when_stopped(rig_host, tmp_path):
    out = tmp_path / "samples.csv"
    res = CliRunner().invoke(cli, ["calibrate", "laser-collect", "--config",
                                   str(_rig_config(tmp_path)), "--out", str(out),
                                   "--rest-s", "0.08", "--step-timeout-s", "5"], input="\n\n\n")
    assert res.exit_code == 1, res.output
    assert "press Enter" in res.stderr
    assert "stopped by the operator after 3 samples; 3 samples kept" in res.stderr
    assert len(L.read_samples_csv(out)) == 3


def test_laser_collect_config_errors(rig_host, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[source]\nplugin = "laser-rig-camera"\n\n[[tracker]]\nplugin = "nope"\n')
    line = _fail_line(run("calibrate", "laser-collect", "--config", cfg, "--out",
                          tmp_path / "s.csv"))
    assert "unknown tracker 'nope'" in line and "laser-rig-em" in line
    cfg.write_text('[source]\nplugin = "laser-rig-camera"\n\n[[tracker]]\n'
                   'plugin = "laser-rig-em"\nsensor = 3\n')
    line = _fail_line(run("calibrate", "laser-collect", "--config", cfg, "--out",
                          tmp_path / "s.csv"))
    assert "tracker[0]] sensor" in line


def test_chessboard_source_options_come_from_the_config(board_host, tmp_path):
    cfg = tmp_path / "cam.toml"
    cfg.write_text('[source]\nplugin = "board-camera"\nn_poses = 2\n')
    res = run("calibrate", "chessboard", "--config", cfg, "--pattern", "9x6",
              "--square-mm", 25, "--out", tmp_path / "c.json")
    # two poses only: the source ends before three views exist (after two progress lines)
    assert res.exit_code == 2
    assert res.output.splitlines()[-1] == ("edge-agent: error: only 2 usable view(s); need at "
                                           "least 3 (rejected: none)")
    cfg.write_text('[source]\nplugin = "board-camera"\nn_poses = "two"\n')
    line = _fail_line(run("calibrate", "chessboard", "--config", cfg, "--pattern", "9x6",
                          "--square-mm", 25, "--out", tmp_path / "c.json"))
    assert "[source] n_poses" in line


def test_chessboard_small_boards_in_image_files_are_used(tmp_path):
    """About 10 px squares: OpenCV's quick board check misses them and its sharpness measure
    cannot read them; the full search finds them and the sharpness is read at twice the size."""
    renderer = br.Renderer(BoardSpec(9, 6, 25.0))
    rng = np.random.default_rng(4)
    for i, tilt in enumerate((0.25, -0.3, 0.35, -0.2)):
        R = cv2.Rodrigues(np.array([tilt, 0.3 - tilt, 0.0]))[0]
        t = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), 2000.0]) \
            - R @ np.append(renderer.board_size_mm() / 2, 0.0)
        cv2.imwrite(str(tmp_path / f"far_{i}.png"),
                    renderer.render(cv2.Rodrigues(R)[0].ravel(), t, rng=rng))
    res = run("calibrate", "chessboard", "--images", tmp_path / "far_*.png", "--pattern", "9x6",
              "--square-mm", 25, "--out", tmp_path / "far.json", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert len(doc["views"]) == 4 and doc["rejected"] == []


def _plane_relabelled(samples_csv, tmp_path, label):
    """The samples with plane 2 called `label` (plane labels need not be consecutive)."""
    rows = samples_csv.read_text().splitlines()
    out = [rows[0]]
    for row in rows[1:]:
        cells = row.split(",")
        cells[1] = label if cells[1] == "2" else cells[1]
        out.append(",".join(cells))
    path = tmp_path / f"plane{label}.csv"
    path.write_text("\n".join(out) + "\n")
    return path, out


def test_laser_names_planes_by_their_labels(samples_csv, tmp_path):
    path, rows = _plane_relabelled(samples_csv, tmp_path, "5")
    res = run("calibrate", "laser", path, "--image-size", "640x480", "--out", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert "  plane 1     " in res.stdout and "  plane 5     " in res.stdout
    assert json.loads((tmp_path / "r.json").read_text())["plane_labels"] == [1, 5]
    # plane 5 with one orientation group only
    first5 = next(i for i, r in enumerate(rows) if r.split(",")[1] == "5")
    group = rows[first5].split(",")[2]
    path.write_text("\n".join(r for r in rows if r.split(",")[1] != "5"
                              or r.split(",")[2] == group) + "\n")
    line = _fail_line(run("calibrate", "laser", path, "--image-size", "640x480",
                          "--out", tmp_path / "r2.json"))
    assert "plane 5 has fewer than two orientation groups" in line


def test_laser_spot_outside_the_image_size_names_the_line(samples_csv, tmp_path):
    rows = samples_csv.read_text().splitlines()
    first = next(n for n, r in enumerate(rows[1:], 2)
                 if float(r.split(",")[19]) > 319.5 or float(r.split(",")[20]) > 239.5)
    line = _fail_line(run("calibrate", "laser", samples_csv, "--image-size", "320x240",
                          "--out", tmp_path / "r.json"))
    assert f"line {first}: spot (" in line and "outside the 320x240 image" in line
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("damage, where", [
    (lambda data: data.replace(b"\n4,", b"\n4\xe9,", 1), "line 6: not UTF-8 text (byte 0xE9)"),
    (lambda data: data.replace(b"\n7,", b"\n" + b"7" * 200_000 + b",", 1),
     "line 9: field larger than field limit"),
])
def test_laser_undecodable_or_oversized_csv_is_one_line(samples_csv, tmp_path, damage, where):
    bad = tmp_path / "bad.csv"
    bad.write_bytes(damage(samples_csv.read_bytes()))
    line = _fail_line(run("calibrate", "laser", bad, "--image-size", "640x480",
                          "--out", tmp_path / "r.json"))
    assert f"bad.csv {where}" in line
