import json
import shutil
import sqlite3
import subprocess
import sys
import time

import click
import pytest
from click.testing import CliRunner

from edge_agent import config as config_mod
from edge_agent.cli import cli
from edge_agent.cli_record import run_recorder  # also registers the commands
from edge_agent.recorder import Recorder
from agent_config import record_config


@pytest.fixture(scope="module")
def module_host():
    import fakeplugins
    from edge_agent import cli as cli_mod
    from edge_agent.plugins import PluginHost

    host = PluginHost(strict=False)
    host.load_entrypoints()
    host.add(fakeplugins, name="fakeplugins", origin="tests")
    cli_mod.set_host(host)
    yield host
    cli_mod.set_host(None)


@pytest.fixture(scope="module")
def recorded_db(tmp_path_factory, module_host):
    tmp_path, cli_host = tmp_path_factory.mktemp("cli"), module_host
    start = time.monotonic_ns() + int(0.1e9)
    cfg = config_mod.parse({
        "store": {"path": str(tmp_path / "s.db")},
        "source": {"plugin": "scripted", "n_frames": 250, "start_ns": start, "go_s": [0.3]},
        "detector": {"plugin": "truth"}, "estimator": {"plugin": "truth"},
        "tracker": [{"plugin": "scripted-em", "start_ns": start, "go_s": [0.3]}],
        "session": {"subject": "P042", "trials": 1, "trial_duration_s": 1.5, "pre_roll_s": 0.2},
    }, cli_host, base_dir=tmp_path)
    Recorder(cfg, cli_host, go_schedule_ns=[start + int(0.3e9)]).run()
    return cfg.store_path


def run(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


def test_plugins_json_lists_every_field(module_host):
    rows = json.loads(run("plugins", "--json").output)
    row = next(r for r in rows if r["name"] == "scripted")
    assert set(row) >= {"name", "kind", "origin", "available", "error"}
    assert (row["kind"], row["origin"], row["available"]) == ("source", "tests", True)


def test_sessions_json(recorded_db):
    rows = json.loads(run("sessions", "--db", recorded_db, "--json").output)
    assert rows == [{"id": 1, "subject": "P042", "started_utc": rows[0]["started_utc"], "n_trials": 1}]


def test_export_json_follows_the_contract(recorded_db, tmp_path):
    out = tmp_path / "s.json"
    res = run("export", "--db", recorded_db, "--session", 1, "--format", "json", "--out", out)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert set(doc["session"]) >= {"id", "subject", "started_utc", "plugins", "config"}
    assert {"name": "scripted", "kind": "source", "version": ""} in doc["session"]["plugins"]
    t = doc["trials"][0]
    assert set(t) >= {"id", "index", "status", "go_t_ns", "start_t_ns", "end_t_ns", "n_frames",
                      "n_dropped", "events", "tracker_samples", "metrics"}
    assert t["status"] == "complete" and t["events"][0]["kind"] == "go"
    assert set(t["events"][0]) >= {"kind", "t_ns", "seq", "device_t_us"}
    s = t["tracker_samples"][0]
    assert set(s) == {"sensor", "t_ns", "frame", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"}
    assert t["metrics"]["peak_speed_mm_s"] > 400


def test_export_csv_folder(recorded_db, tmp_path):
    out = tmp_path / "csv"
    assert run("export", "--db", recorded_db, "--session", 1, "--format", "csv", "--out", out).exit_code == 0
    assert (out / "metrics.csv").read_text().startswith("trial_id,name,value")


@pytest.mark.parametrize("args, message", [
    (["sessions", "--db", "/nonexistent.db"], "no such database"),
    (["export", "--db", "{db}", "--session", "99", "--out", "{tmp}/x.json"], "no session 99"),
    (["export", "--db", "{db}", "--session", "1", "--format", "xml", "--out", "{tmp}/x"], "unknown export format 'xml'"),
    (["process", "/nonexistent.avi", "--detector", "truth", "--estimator", "truth", "--out", "{tmp}/o.csv"], "no such file"),
    (["record", "--config", "/nonexistent.toml"], "cannot read config"),
])
def test_bad_input_is_exit_2_with_one_line(recorded_db, tmp_path, args, message):
    args = [a.format(db=recorded_db, tmp=tmp_path) for a in args]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2
    lines = [l for l in res.output.splitlines() if l.strip()]
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("edge-agent: error:")


def test_console_script_bad_config_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[source]\nplugin = \"nope\"\n")
    res = subprocess.run([sys.executable, "-m", "edge_agent", "record", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "unknown source 'nope' (available:" in res.stderr
    assert "Traceback" not in res.stderr


def test_record_with_a_missing_serial_port_is_exit_1(tmp_path):
    cfg = record_config(tmp_path, '[source]\nplugin = "synthetic"\nwidth = 320\nheight = 240\n'
                                  '[[trigger]]\nplugin = "serial-trigger"\nport = "/dev/ttyNOPE0"\n')
    res = subprocess.run([sys.executable, "-m", "edge_agent", "record", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("edge-agent: error: trigger 'serial-trigger' cannot start") and "/dev/ttyNOPE0" in last
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("source", ['plugin = "v4l2"\ndevice = "/dev/video77"', 'plugin = "depthai"'])
def test_record_without_a_camera_is_exit_1_within_15_s(tmp_path, source):
    if "depthai" in source:
        pytest.importorskip("depthai")
    (tmp_path / "cam.json").write_text(json.dumps({"image_size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                                                    "dist": [0, 0, 0, 0, 0]}))
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f'[source]\n{source}\n[estimator]\nplugin = "marker-depth"\ncalibration = "cam.json"\n')
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "edge_agent", "record", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60)
    assert time.monotonic() - t0 < 15
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("edge-agent: error: source ")


@pytest.mark.parametrize("flags, level", [([], "ERROR"), (["--log-level", "DEBUG"], "DEBUG")])
def test_the_config_log_level_holds_unless_the_command_line_sets_one(tmp_path, flags, level):
    import logging

    cfg = record_config(tmp_path, '[source]\nplugin = "synthetic"\nwidth = 320\nheight = 240\n'
                                  '[[trigger]]\nplugin = "serial-trigger"\nport = "/dev/ttyNOPE0"\n'
                                  '[log]\nlevel = "ERROR"\n')
    root = logging.getLogger()
    before = root.level
    try:
        res = CliRunner().invoke(cli, [*flags, "record", "--config", str(cfg)])
        assert res.exit_code == 1  # the port is missing: the config was read, then it failed
        assert logging.getLevelName(root.level) == level
    finally:
        root.setLevel(before)


def _corrupt_copy(src, dst, table):
    """A copy of `src` with the root page of `table` overwritten, as a failing disk leaves it."""
    shutil.copy(src, dst)
    con = sqlite3.connect(dst)
    page_size = con.execute("pragma page_size").fetchone()[0]
    root = con.execute("select rootpage from sqlite_master where name = ?", [table]).fetchone()[0]
    con.close()
    with open(dst, "r+b") as f:
        f.seek((root - 1) * page_size)
        f.write(b"\xa5" * page_size)


@pytest.mark.parametrize("command", [["sessions"], ["export", "--session", "1", "--out", "x.json"]])
def test_a_corrupt_page_is_exit_2_with_one_line(recorded_db, tmp_path, command):
    bad = tmp_path / "bad.db"
    _corrupt_copy(recorded_db, bad, "sessions")
    res = CliRunner().invoke(cli, [command[0], "--db", str(bad), *command[1:]])
    assert res.exit_code == 2, res.output
    lines = [l for l in res.output.splitlines() if l.strip()]
    assert lines == [f"edge-agent: error: {bad}: the database is corrupt: database disk image is "
                     "malformed"]


def test_recording_into_another_applications_database_is_bad_config(foreign_db):
    cfg = record_config(foreign_db.parent, f'[store]\npath = "{foreign_db.name}"\n')
    res = subprocess.run([sys.executable, "-m", "edge_agent", "record", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr  # the unit does not restart on 2
    assert res.stderr.strip() == (f"edge-agent: error: {foreign_db}: not an edge-agent "
                                  "database (no _edge_agent_migrations table); left unchanged")


def test_reading_another_applications_database_refuses_it_untouched(module_host, foreign_db):
    other = foreign_db
    res = CliRunner().invoke(cli, ["sessions", "--db", str(other)])
    assert res.exit_code == 2
    assert res.output.strip() == (f"edge-agent: error: {other}: not an edge-agent database "
                                  "(no _edge_agent_migrations table); left unchanged")
    con = sqlite3.connect(other)
    assert [r[0] for r in con.execute("select name from sqlite_master")] == ["customers"]


def _scripted_config(tmp_path, host, start, **tables):
    return config_mod.parse({
        "store": {"path": str(tmp_path / "r.db")},
        "source": {"plugin": "scripted", "n_frames": 250, "start_ns": start, "go_s": [0.3]},
        "detector": {"plugin": "truth"}, "estimator": {"plugin": "truth"},
        "session": {"trial_duration_s": 1.5, "pre_roll_s": 0.2}, **tables,
    }, host, base_dir=tmp_path)


def test_a_plugin_failing_while_recording_is_exit_1(module_host, tmp_path):
    start = time.monotonic_ns() + int(0.1e9)
    cfg = _scripted_config(tmp_path, module_host, start,
                           detector={"plugin": "truth", "fail_after_frames": 40})
    with pytest.raises(click.ClickException) as err:
        run_recorder(cfg, module_host, go_schedule_ns=[start + int(0.3e9)])
    assert err.value.exit_code == 1 and err.value.message == "truth: scripted detector failure"


def test_a_plugin_refusing_its_config_at_start_up_is_exit_2(module_host, tmp_path):
    cfg = _scripted_config(tmp_path, module_host, time.monotonic_ns(),
                           estimator={"plugin": "marker-depth", "calibration": "nope.json"})
    with pytest.raises(click.ClickException) as err:
        run_recorder(cfg, module_host)
    assert err.value.exit_code == 2 and "nope.json: no such file" in err.value.message


def test_export_over_its_own_database_is_refused(recorded_db, tmp_path):
    """It overwrote the database with the JSON, with exit 0: every session was gone."""
    before = recorded_db.read_bytes()
    res = CliRunner().invoke(cli, ["export", "--db", str(recorded_db), "--session", "1",
                                   "--out", str(recorded_db)])
    assert res.exit_code == 2 and "would be overwritten" in res.output, res.output
    assert recorded_db.read_bytes() == before


@pytest.mark.parametrize("out, message", [
    ("missing/s.json", "no such directory"),
    ("afile/s.json", "is a file, not a directory"),
])
def test_export_to_a_folder_that_cannot_hold_it_is_bad_usage(recorded_db, tmp_path, out,
                                                              message):
    (tmp_path / "afile").write_text("x")
    res = CliRunner().invoke(cli, ["export", "--db", str(recorded_db), "--session", "1",
                                   "--out", str(tmp_path / out)])
    assert res.exit_code == 2 and message in res.output, res.output


def test_demo_workdir_that_is_a_file_is_bad_usage(tmp_path):
    (tmp_path / "w").write_text("x")
    res = CliRunner().invoke(cli, ["demo", "--workdir", str(tmp_path / "w")])
    assert res.exit_code == 2 and "is a file" in res.output, res.output


def _disk_error(*args, **kwargs):
    exc = sqlite3.OperationalError("disk I/O error")
    exc.sqlite_errorcode = sqlite3.SQLITE_IOERR_WRITE
    raise exc


def test_a_failing_disk_is_a_runtime_failure_not_a_bad_database(recorded_db, monkeypatch,
                                                                foreign_db):
    """A full or failing disk said 'not an edge-agent database or corrupt' with exit 2, and
    the unit does not restart on 2: the box stopped recording for good."""
    from edge_agent.store import store as store_mod

    monkeypatch.setattr(store_mod, "migrate", _disk_error)
    res = CliRunner().invoke(cli, ["sessions", "--db", str(recorded_db)])
    assert res.exit_code == 1, res.output
    assert res.output.strip() == (f"edge-agent: error: {recorded_db}: cannot update the "
                                  "database: disk I/O error")
    cfg = record_config(recorded_db.parent, f'[store]\npath = "{recorded_db.name}"\n',
                        name="disk.toml")
    monkeypatch.setattr(store_mod.sqlite3, "connect", _disk_error)
    res = CliRunner().invoke(cli, ["record", "--config", str(cfg)])
    assert res.exit_code == 1 and "cannot read the database: disk I/O error" in res.output
    monkeypatch.undo()
    res = CliRunner().invoke(cli, ["sessions", "--db", str(foreign_db)])
    assert res.exit_code == 2 and "not an edge-agent database" in res.output


@pytest.mark.parametrize("args, message", [
    (["export", "--db", "x.db"], "Missing option '--session'. (see 'edge-agent export --help')"),
    (["sessions", "--db"], "Option '--db' requires an argument."),
    (["nope"], "No such command 'nope'."),
])
def test_usage_errors_are_one_line_and_exit_2(args, message):
    """click printed four lines (usage, hint, blank line, error)."""
    res = subprocess.run([sys.executable, "-m", "edge_agent", *args], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edge-agent: error: ") and message in lines[0]
