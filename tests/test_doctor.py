"""`edge-agent doctor`: what it lists from a (temporary) /dev, plugin health, and the health of
a configured source, with the exit codes of DESIGN §8."""

from __future__ import annotations

import json
import subprocess
import sys
import types

import pytest
from click.testing import CliRunner

from edge_agent import cli_doctor
from edge_agent.cli import cli
from edge_agent.hookspecs import hookimpl


def run(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


@pytest.fixture
def fakedev(tmp_path, monkeypatch):
    """/dev with a webcam (capture + metadata node), a stray node, two serial adapters."""
    dev, sys_v4l = tmp_path / "dev", tmp_path / "sys"
    (dev / "v4l" / "by-id").mkdir(parents=True)
    (dev / "serial" / "by-id").mkdir(parents=True)
    (dev / "edge-agent").mkdir()
    for n, name in ((0, "HD Pro Webcam C920"), (1, "HD Pro Webcam C920"), (4, "vivid")):
        (dev / f"video{n}").write_bytes(b"")
        (sys_v4l / f"video{n}").mkdir(parents=True)
        (sys_v4l / f"video{n}" / "name").write_text(name + "\n")
    (dev / "v4l" / "by-id" / "usb-046d_C920_A1B2-video-index0").symlink_to("../../video0")
    (dev / "v4l" / "by-id" / "usb-046d_C920_A1B2-video-index1").symlink_to("../../video1")
    for tty in ("ttyUSB0", "ttyACM0"):
        (dev / tty).write_bytes(b"")
    (dev / "serial" / "by-id" / "usb-FTDI_FT232R_A9XYZ-if00-port0").symlink_to("../../ttyUSB0")
    (dev / "edge-agent" / "ftdi-A9XYZ").symlink_to("../ttyUSB0")
    monkeypatch.setattr(cli_doctor, "DEV_DIR", str(dev))
    monkeypatch.setattr(cli_doctor, "SYS_V4L_DIR", str(sys_v4l))

    def port(device, vid, pid, serial, desc):
        return types.SimpleNamespace(device=str(dev / device), vid=vid, pid=pid, hwid="USB",
                                     serial_number=serial, description=desc)

    ports = [port("ttyUSB0", 0x0403, 0x6001, "A9XYZ", "FT232R USB UART"),
             port("ttyACM0", 0x2341, 0x0043, "95530", "Arduino Uno"),
             types.SimpleNamespace(device="/dev/ttyS0", vid=None, pid=None, hwid="n/a",
                                   serial_number=None, description="n/a")]
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    return dev


def test_lists_cameras_with_stable_names_and_serial_ports(fakedev, cli_host):
    res = run("doctor", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    cams = {c["path"].rsplit("/", 1)[1]: c for c in doc["cameras"]["v4l2"]}
    assert list(cams) == ["video0", "video1", "video4"]
    assert cams["video0"]["name"] == "HD Pro Webcam C920"
    assert cams["video0"]["by_id"][0].endswith("usb-046d_C920_A1B2-video-index0")
    assert cams["video0"]["capture_node"] is True and cams["video1"]["capture_node"] is False
    assert cams["video4"]["by_id"] == [] and cams["video4"]["capture_node"] is None
    ports = {p["path"].rsplit("/", 1)[1]: p for p in doc["serial_ports"]}
    assert list(ports) == ["ttyACM0", "ttyUSB0"]  # the placeholder ttyS0 is left out
    assert (ports["ttyUSB0"]["vid"], ports["ttyUSB0"]["pid"]) == ("0403", "6001")
    assert sorted(n.rsplit("/", 2)[-2] for n in ports["ttyUSB0"]["stable_names"]) == \
        ["by-id", "edge-agent"]
    assert ports["ttyACM0"]["stable_names"] == []
    assert set(doc["cameras"]["oak"]) == {"available", "error", "devices"}
    assert doc["sources"] == []


def test_human_report(fakedev, cli_host):
    res = run("doctor")
    assert res.exit_code == 0
    assert "HD Pro Webcam C920" in res.stdout and "usb-046d_C920_A1B2-video-index0" in res.stdout
    assert "0403:6001 FT232R USB UART" in res.stdout
    assert "plugins:" in res.stdout


def test_no_cameras_at_all(tmp_path, monkeypatch, cli_host):
    monkeypatch.setattr(cli_doctor, "DEV_DIR", str(tmp_path))
    res = run("doctor")
    assert "none: no /dev/video*" in res.stdout


def test_oak_listing_without_depthai(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "depthai" else real(name, *a))
    assert cli_doctor.oak_devices() == {"available": False, "error": "depthai is not installed",
                                        "devices": []}


def test_oak_listing_with_depthai_takes_under_15_s():
    pytest.importorskip("depthai")
    import time

    t0 = time.monotonic()
    oak = cli_doctor.oak_devices()
    assert time.monotonic() - t0 < 15
    assert oak["available"] is True and isinstance(oak["devices"], list)



def test_native_output_during_the_oak_listing_goes_to_stderr():
    """depthai's logger writes to descriptor 1: `doctor --json` printed its warning before the
    JSON document, which then did not parse."""
    code = ("import os\nfrom edge_agent.cli_doctor import _native_stdout_to_stderr\n"
            "with _native_stdout_to_stderr():\n    os.write(1, b'[depthai] [warning] no USB')\n"
            "print('{}')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout == "{}\n" and "[depthai] [warning] no USB" in res.stderr
    res = subprocess.run([sys.executable, "-m", "edge_agent", "doctor", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert "cameras" in json.loads(res.stdout)

class BrokenPlugin:
    @hookimpl
    def register_sources(self, register):
        raise RuntimeError("cannot talk to its SDK")


def test_plugin_health_shows_failures_and_unavailable(cli_host):
    cli_host.add(BrokenPlugin(), name="broken-camera", origin="tests")
    doc = json.loads(run("doctor", "--json").stdout)
    failed = {f["name"]: f for f in doc["plugins"]["failed"]}
    assert failed["broken-camera"]["error"] == "RuntimeError: cannot talk to its SDK"
    assert doc["plugins"]["n_available"] > 0
    assert all(set(u) == {"name", "kind", "error"} for u in doc["plugins"]["unavailable"])


def _config(tmp_path, source):
    lines = ["[source]"] + [f"{k} = {json.dumps(v)}" for k, v in source.items()]
    lines += ['[detector]', 'plugin = "truth"', '[estimator]', 'plugin = "truth"']
    path = tmp_path / "config.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_configured_source_health(tmp_path, cli_host):
    cfg = _config(tmp_path, {"plugin": "v4l2", "emulate": "fake", "width": 160, "height": 120})
    res = run("doctor", "--json", "--config", cfg, "--seconds", "0.5")
    assert res.exit_code == 0, res.output
    (src,) = json.loads(res.stdout)["sources"]
    assert src["ok"] is True and src["error"] is None
    assert src["frames_read"] >= 20
    assert src["health"]["fps"] == pytest.approx(60, rel=0.1)
    assert src["health"]["n_dropped"] == 0
    assert src["info"]["negotiated"]["width"] == 160 and src["info"]["backend"] == "fake"


def test_configured_source_missing_is_exit_1_after_the_report(tmp_path, cli_host):
    cfg = _config(tmp_path, {"plugin": "v4l2", "device": str(tmp_path / "video9")})
    res = run("doctor", "--json", "--config", cfg, "--seconds", "0.2")
    assert res.exit_code == 1
    (src,) = json.loads(res.stdout)["sources"]
    assert src["ok"] is False and "video9 does not exist; cameras present:" in src["error"]
    assert res.stderr.count("\n") == 1
    assert res.stderr.startswith("edge-agent: error: source 'v4l2' is not working: v4l2: ")


def test_bad_config_is_exit_2(tmp_path, cli_host):
    cfg = _config(tmp_path, {"plugin": "v4l2", "fsp": 30})
    res = run("doctor", "--config", cfg)
    assert res.exit_code == 2
    assert "unknown key 'fsp'" in res.stderr


def test_shipped_example_config_is_valid(host):
    import tomllib
    from pathlib import Path

    from edge_agent import config as config_mod

    deploy = Path(__file__).resolve().parent.parent / "deploy"
    raw = tomllib.loads((deploy / "config.example.toml").read_text())
    for kind in ("detector", "estimator"):
        if raw[kind]["plugin"] not in host.providers[kind]:
            pytest.skip(f"{kind} {raw[kind]['plugin']} is not installed here")
    cfg = config_mod.parse(raw, host, base_dir=deploy)
    assert cfg.source.plugin == "v4l2" and cfg.triggers and cfg.trackers
