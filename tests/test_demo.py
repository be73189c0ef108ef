"""`edge-agent demo` end to end, as a user runs it: 5 complete trials whose metrics match the
synthetic ground truth within 5%."""

import json
import os
import sqlite3
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

CHECKED = ("peak_speed_mm_s", "peak_aperture_mm", "reaction_time_s", "movement_time_s")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("demo")
    res = subprocess.run([sys.executable, "-m", "edge_agent", "demo", "--workdir", str(workdir),
                          "--json"], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr
    return workdir, json.loads(res.stdout)


def test_demo_stores_five_complete_trials_matching_truth(demo_run):
    workdir, report = demo_run
    trials = report["trials"]
    assert [t["status"] for t in trials] == ["complete"] * 5
    for t in trials:
        for name in CHECKED:
            got, want = t["metrics"][name], t["truth"][name]
            assert got == pytest.approx(want, rel=0.05), (t["index"], name, got, want)
    con = sqlite3.connect(workdir / "edge-agent.db")
    assert con.execute("select count(*) from trials where status = 'complete'").fetchone()[0] == 5
    # markers say nothing about which hand they are on
    assert con.execute("select count(*) from frames where hand is not null").fetchone()[0] == 0
    assert con.execute("pragma integrity_check").fetchone()[0] == "ok"


def test_demo_writes_report_and_videos(demo_run):
    workdir, report = demo_run
    summary = json.loads((workdir / "report" / "summary.json").read_text())
    assert len(summary["trials"]) == 5
    session = json.loads((workdir / "report" / f"session-{report['session']}.json").read_text())
    for t in session["trials"]:
        assert (workdir / t["video_path"]).stat().st_size > 10_000
        lines = (workdir / t["timestamps_path"]).read_text().splitlines()
        assert lines[0] == "frame,t_ns" and len(lines) - 1 == t["n_frames"]
    # The agent keeps up with the 60 fps camera; a loaded machine may still cost a frame or
    # two (benchmarks/bench_pipeline.py measures the drops on an idle machine).
    frames = sum(t["n_frames"] for t in session["trials"])
    assert sum(t["n_dropped"] for t in session["trials"]) <= 0.005 * frames


def test_demo_runs_with_the_learned_detector_on_the_photo_clip(tmp_path):
    res = subprocess.run([sys.executable, "-m", "edge_agent", "demo", "--workdir", str(tmp_path),
                          "--trials", "1", "--detector", "onnx-hands", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    (trial,) = json.loads(res.stdout)["trials"]
    assert trial["status"] == "complete" and trial["n_frames"] > 400
    m = trial["metrics"]
    # the photo moves 0.35 s after GO; onset needs 50 mm/s, a fraction of the way into it
    assert 0.35 < m["reaction_time_s"] < 0.6
    assert m["peak_speed_mm_s"] > 100 and 40 < m["peak_aperture_mm"] < 150
    con = sqlite3.connect(tmp_path / "edge-agent.db")
    names = {r[0] for r in con.execute("select distinct name from keypoints")}
    assert {"wrist", "thumb_tip", "index_tip", "pinky_tip"} <= names
    # the photo's hand is a left hand (MediaPipe's fixture says "Right", mirrored)
    hands = con.execute("select hand, min(hand_score), count(*) from frames "
                        "where hand is not null group by hand").fetchall()
    assert [h[0] for h in hands] == ["left"] and hands[0][1] > 0.5
    assert hands[0][2] > 0.9 * trial["n_frames"]


def test_demo_rejects_an_unknown_detector(tmp_path):
    res = subprocess.run([sys.executable, "-m", "edge_agent", "demo", "--workdir", str(tmp_path),
                          "--detector", "nope"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "unknown detector 'nope' (available:" in res.stderr


def test_demo_with_unprovisioned_models_is_one_line_and_exit_2(tmp_path):
    """It was a PluginUnavailable traceback with exit 1."""
    env = {**os.environ, "EDGE_AGENT_DATA_DIR": str(tmp_path / "no-models")}
    res = subprocess.run([sys.executable, "-m", "edge_agent", "demo", "--workdir",
                          str(tmp_path / "w"), "--trials", "1", "--detector", "onnx-hands"],
                         capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "run edge-agent models provision" in lines[0], res.stderr


def test_a_demo_whose_go_is_lost_ends_and_says_so(tmp_path, monkeypatch):
    """A GO sent before the agent listened (a slow start) left the demo waiting forever."""
    from click.testing import CliRunner

    from edge_agent import cli_record  # noqa: F401 - registers demo
    from edge_agent import demo as demo_mod
    from edge_agent.cli import cli
    from hil_mocks import trigger_box

    class LosesTheFirstGo(trigger_box.TriggerBox):
        def __init__(self, *args, go_schedule_ns=(), **kwargs):
            super().__init__(*args, go_schedule_ns=list(go_schedule_ns)[1:], **kwargs)

    monkeypatch.setattr(trigger_box, "TriggerBox", LosesTheFirstGo)
    monkeypatch.setattr(demo_mod, "DEMO_GRACE_S", 1.0)
    res = CliRunner().invoke(cli, ["demo", "--workdir", str(tmp_path), "--trials", "2"])
    assert res.exit_code == 1, res.output
    assert "1 of 2 trials were not recorded: their GO cue was not received" in res.output
