import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from edge_agent import cli_compare  # noqa: F401
from edge_agent.cli import cli
from edge_agent.cli_record import write_trajectory
from edge_agent.kinematics import KinematicsParams
from edge_agent.types import Point3D
from fakeplugins import ScriptedHand

HAND = ScriptedHand([0.5])


def write_em(path, offset_s, rate_hz=100.0):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "sensor", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"])
        for t in np.arange(0, 3.5, 1 / rate_hz):
            for name, p in HAND.points(t).items():
                w.writerow([f"{t + offset_s:.5f}", name, *[f"{v:.4f}" for v in p], 1, 0, 0, 0])


def write_cam(path, aperture_bias_mm=0.0, noise_mm=0.0, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for i, t in enumerate(np.arange(0.2, 3.2, 1 / 60)):
        pts = HAND.points(t)
        pts["thumb_tip"] = pts["thumb_tip"] + [0, -aperture_bias_mm / 2, 0]
        pts["index_tip"] = pts["index_tip"] + [0, aperture_bias_mm / 2, 0]
        rows.append((i, t, [Point3D(n, *(pts[n] + rng.normal(0, noise_mm, 3)))
                            for n in ("thumb_tip", "index_tip", "wrist")]))
    write_trajectory(path, rows, KinematicsParams())



def write_inputs(tmp_path, em_offset_s=0.0):
    """The cam.csv and em.csv `run_compare` reads: one reach, EM `em_offset_s` late."""
    write_cam(tmp_path / "cam.csv")
    write_em(tmp_path / "em.csv", em_offset_s)


def run_compare(tmp_path, *args, out="r.json"):
    """`compare` on the cam.csv and em.csv in `tmp_path`, into `out` there."""
    return CliRunner().invoke(cli, ["compare", "--camera", tmp_path / "cam.csv", "--em",
                                    tmp_path / "em.csv", "--out", tmp_path / out, *args])

def test_offset_is_found_and_agreement_is_tight(tmp_path):
    write_em(tmp_path / "em.csv", offset_s=0.120)
    write_cam(tmp_path / "cam.csv", noise_mm=0.3)
    out = tmp_path / "r.json"
    res = CliRunner().invoke(cli, ["compare", "--camera", tmp_path / "cam.csv", "--em",
                                   tmp_path / "em.csv", "--out", out])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["offset_s"] == pytest.approx(0.120, abs=0.004)
    assert r["wrist_speed_mm_s"]["r"] > 0.99
    assert r["aperture_mm"]["rmse"] < 1.5
    assert set(r["aperture_mm"]) == {"n", "rmse", "mae", "r", "bias", "loa_low", "loa_high"}


def test_bias_and_limits_of_agreement(tmp_path):
    write_em(tmp_path / "em.csv", offset_s=0.0)
    write_cam(tmp_path / "cam.csv", aperture_bias_mm=3.0)
    out = tmp_path / "r.json"
    CliRunner().invoke(cli, ["compare", "--camera", tmp_path / "cam.csv", "--em", tmp_path / "em.csv",
                             "--out", out, "--offset-s", "0"])
    ap = json.loads(out.read_text())["aperture_mm"]
    assert ap["bias"] == pytest.approx(3.0, abs=0.2)
    assert ap["loa_low"] < ap["bias"] < ap["loa_high"]


def test_malformed_em_csv_names_the_line(tmp_path):
    write_cam(tmp_path / "cam.csv")
    bad = tmp_path / "em.csv"
    write_em(bad, 0.0)
    lines = bad.read_text().splitlines()
    lines[5] = "0.04,wrist,abc,0,0,1,0,0,0"
    bad.write_text("\n".join(lines) + "\n")
    res = CliRunner().invoke(cli, ["compare", "--camera", tmp_path / "cam.csv", "--em", bad,
                                   "--out", tmp_path / "r.json"])
    assert res.exit_code == 2 and "line 6: x_mm is not a number" in res.output


@pytest.mark.parametrize("which, line, message", [
    ("em", "nan,wrist,0,0,0,1,0,0,0", "line 6: t_s is not a finite number: 'nan'"),
    ("em", "0.04,index_tip,inf,0,0,1,0,0,0", "line 6: x_mm is not a finite number: 'inf'"),
    ("cam", None, "t_s is not a finite number: 'nan'"),
])
def test_non_finite_numbers_are_named_not_dropped(tmp_path, which, line, message):
    """A nan time dropped the whole aperture comparison (or was a traceback) with exit 0."""
    write_inputs(tmp_path)
    path = tmp_path / f"{which}.csv"
    lines = path.read_text().splitlines()
    if which == "cam":
        first = lines[5].split(",")
        lines[5] = ",".join(["nan" if c == "t_s" else v
                             for c, v in zip(lines[0].split(","), first)])
    else:
        lines[5] = line
    path.write_text("\n".join(lines) + "\n")
    res = run_compare(tmp_path)
    assert res.exit_code == 2 and message in res.output, res.output


@pytest.mark.parametrize("offset, message", [
    ("nan", "--offset-s must be a finite number"),
    ("inf", "--offset-s must be a finite number"),
    ("100", "do not overlap at offset 100 s"),
])
def test_an_offset_that_compares_nothing_is_bad_usage(tmp_path, offset, message):
    write_inputs(tmp_path)
    res = run_compare(tmp_path, "--offset-s", offset)
    assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "r.json").exists()


def test_an_offset_beyond_the_search_is_not_reported_as_found(tmp_path):
    write_inputs(tmp_path, em_offset_s=0.8)
    res = run_compare(tmp_path)
    assert res.exit_code == 2 and "edge of the ±0.5 s search" in res.output, res.output
    assert "--offset-s" in res.output


@pytest.mark.parametrize("out, message", [
    ("em.csv", "would be overwritten"),
    ("missing/r.json", "no such directory"),
    (".", "is a directory"),
])
def test_an_output_that_cannot_be_written_or_is_an_input_is_refused(tmp_path, out, message):
    write_inputs(tmp_path)
    em_before = (tmp_path / "em.csv").read_bytes()
    res = run_compare(tmp_path, out=out)
    assert res.exit_code == 2 and message in res.output, res.output
    assert (tmp_path / "em.csv").read_bytes() == em_before


def test_csvs_from_a_spreadsheet_are_read_and_other_encodings_named(tmp_path):
    write_inputs(tmp_path)
    em = tmp_path / "em.csv"
    em.write_bytes(b"\xef\xbb\xbf" + em.read_bytes())  # the byte-order mark Excel writes
    res = run_compare(tmp_path, "--offset-s", "0")
    assert res.exit_code == 0, res.output
    lines = em.read_bytes().split(b"\n")
    lines[3] = lines[3].replace(b"wrist", b"wr\xefst").replace(b"thumb_tip", b"th\xfcmb")
    em.write_bytes(b"\n".join(lines))
    res = run_compare(tmp_path, "--offset-s", "0")
    assert res.exit_code == 2 and "em.csv line 4: not UTF-8 text" in res.output, res.output
