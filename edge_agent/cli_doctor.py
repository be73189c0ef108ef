"""`edge-agent doctor`: what this box can see, before a session depends on it.

Lists the cameras (V4L2 nodes with their stable /dev/v4l/by-id names, OAK devices when depthai
is installed), the serial ports (with /dev/serial/by-id and the udev names of
deploy/udev/99-edge-agent.rules), the plugin host's health, and — given `--config` — opens the
configured source for a moment and reports its negotiated settings and health. Listing
touches no device; only `--config` opens one.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from . import config as config_mod
from .cli import cli, emit_json, fail_runtime, fail_usage, get_host
from .config import ConfigError
from .plugins import PluginHost, PluginUnavailable
from .source_health import report as source_report
from .types import DeviceLost, PluginContext, PluginError, SourceEnded

#: Where the device nodes are; tests point this at a temporary tree.
DEV_DIR = "/dev"
SYS_V4L_DIR = "/sys/class/video4linux"
#: The stable names deploy/udev/99-edge-agent.rules creates.
UDEV_LINK_DIR = "edge-agent"


def _links(directory: str) -> dict[str, str]:
    return {link: os.path.realpath(link) for link in sorted(glob.glob(os.path.join(directory, "*")))}


def _node_key(path: str) -> tuple[int, str]:
    return (len(path), path)


def v4l2_devices() -> list[dict[str, Any]]:
    """Every /dev/video* node with its driver-reported name and its stable by-id names."""
    by_id = _links(os.path.join(DEV_DIR, "v4l", "by-id"))
    out = []
    for node in sorted(glob.glob(os.path.join(DEV_DIR, "video*")), key=_node_key):
        real = os.path.realpath(node)
        name_file = Path(SYS_V4L_DIR, os.path.basename(real), "name")
        try:
            name = name_file.read_text(encoding="utf-8").strip()
        except OSError:
            name = None
        links = [link for link, target in by_id.items() if target == real]
        out.append({"path": node, "name": name, "by_id": links,
                    "capture_node": any(link.endswith("-video-index0") for link in links)
                    if links else None,
                    "access": os.access(node, os.R_OK | os.W_OK)})
    return out



@contextlib.contextmanager
def _native_stdout_to_stderr() -> Iterator[None]:
    """depthai's native logger writes its warnings (no USB access, say) to file descriptor 1,
    where `--json` prints its one document: meanwhile that descriptor is stderr."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)

def oak_devices() -> dict[str, Any]:
    """OAK devices as depthai sees them (about 0.5 s), or why they cannot be listed."""
    if importlib.util.find_spec("depthai") is None:
        return {"available": False, "error": "depthai is not installed", "devices": []}
    try:
        with _native_stdout_to_stderr():
            import depthai as dai

            devices = dai.Device.getAllAvailableDevices()
    except Exception as exc:  # noqa: BLE001 - a broken USB stack is a finding, not a crash
        return {"available": False, "error": f"{type(exc).__name__}: {exc}", "devices": []}
    return {"available": True, "error": None, "devices": [
        {"id": d.getDeviceId(), "name": d.name, "state": d.state.name,
         "protocol": d.protocol.name, "platform": d.platform.name} for d in devices]}


def serial_ports() -> list[dict[str, Any]]:
    """Serial ports from pyserial, with every stable name that points at each."""
    from serial.tools import list_ports

    stable = {**_links(os.path.join(DEV_DIR, "serial", "by-id")),
              **_links(os.path.join(DEV_DIR, UDEV_LINK_DIR))}
    out = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        if port.hwid in ("n/a", "") and port.vid is None:
            continue  # legacy on-board UART placeholders (/dev/ttyS*) with nothing behind them
        real = os.path.realpath(port.device)
        out.append({"path": port.device, "description": port.description,
                    "vid": f"{port.vid:04x}" if port.vid is not None else None,
                    "pid": f"{port.pid:04x}" if port.pid is not None else None,
                    "serial_number": port.serial_number,
                    "stable_names": [link for link, target in stable.items() if target == real],
                    "access": os.access(port.device, os.R_OK | os.W_OK)})
    return out


def plugin_health(host: PluginHost) -> dict[str, Any]:
    rows = host.listing()
    return {
        "n_available": sum(1 for r in rows if r["available"]),
        "unavailable": [{"name": r["name"], "kind": r["kind"], "error": r["error"]}
                        for r in rows if not r["available"] and r["kind"] is not None],
        "failed": [{"name": f.name, "origin": f.origin, "error": f.error} for f in host.failures],
    }


def source_health(cfg: config_mod.Config, host: PluginHost, seconds: float) -> dict[str, Any]:
    """Open the configured source, read for `seconds`, report; never raises for device faults."""
    choice = cfg.source
    report: dict[str, Any] = {"plugin": choice.plugin, "ok": False, "error": None,
                              "frames_read": 0, "health": None, "info": None}
    with tempfile.TemporaryDirectory(prefix="edge-agent-doctor-") as tmp:
        ctx = PluginContext(config_dir=cfg.base_dir, data_dir=Path(tmp))
        source = None
        try:
            source = host.get("source", choice.plugin).create(choice.options, ctx)
            source.open()
            deadline = time.monotonic() + seconds
            while (remaining := deadline - time.monotonic()) > 0:
                if source.read(min(0.5, remaining)) is not None:
                    report["frames_read"] += 1
            report["ok"] = report["frames_read"] > 0
            if not report["ok"]:
                report["error"] = f"no frame within {seconds:g} s"
        except (PluginError, PluginUnavailable, DeviceLost, SourceEnded) as exc:
            report["error"] = str(exc) or type(exc).__name__
        except Exception as exc:  # noqa: BLE001 - doctor reports a broken plugin, it does not crash
            report["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            if source is not None:
                for what in ("health", "info"):
                    if (value := source_report(source, what)) is not None:
                        report[what] = value
                try:
                    source.close()
                except Exception as exc:  # noqa: BLE001
                    report["error"] = report["error"] or f"close failed: {exc}"
    return report


def collect(host: PluginHost, cfg: config_mod.Config | None, seconds: float) -> dict[str, Any]:
    return {
        "cameras": {"v4l2": v4l2_devices(), "oak": oak_devices()},
        "serial_ports": serial_ports(),
        "plugins": plugin_health(host),
        "sources": [source_health(cfg, host, seconds)] if cfg is not None else [],
    }


def _print_report(doc: dict[str, Any]) -> None:
    echo = click.echo
    echo("cameras (V4L2):")
    for dev in doc["cameras"]["v4l2"] or [None]:
        if dev is None:
            echo("  none: no /dev/video* (webcam unplugged, or no uvcvideo driver)")
            continue
        names = ", ".join(dev["by_id"]) or "no by-id name"
        access = "" if dev["access"] else "  [NO ACCESS: user not in group 'video'?]"
        echo(f"  {dev['path']:14} {dev['name'] or '?'}  ({names}){access}")
    oak = doc["cameras"]["oak"]
    echo("cameras (OAK):")
    if not oak["available"]:
        echo(f"  cannot list: {oak['error']}")
    for d in oak["devices"]:
        echo(f"  {d['id']} {d['name']} {d['state']} {d['protocol']}")
    if oak["available"] and not oak["devices"]:
        echo("  none")
    echo("serial ports:")
    for p in doc["serial_ports"] or [None]:
        if p is None:
            echo("  none")
            continue
        ids = f"{p['vid']}:{p['pid']}" if p["vid"] else "-"
        names = ", ".join(p["stable_names"]) or "no stable name"
        access = "" if p["access"] else "  [NO ACCESS: user not in group 'dialout'?]"
        echo(f"  {p['path']:14} {ids:9} {p['description']}  ({names}){access}")
    plugins = doc["plugins"]
    echo(f"plugins: {plugins['n_available']} available, {len(plugins['unavailable'])} "
         f"unavailable, {len(plugins['failed'])} failed to load")
    for r in plugins["unavailable"]:
        echo(f"  unavailable {r['kind']} {r['name']}: {r['error']}")
    for r in plugins["failed"]:
        echo(f"  failed {r['name']} ({r['origin']}): {r['error']}")
    for s in doc["sources"]:
        state = "ok" if s["ok"] else f"FAILED: {s['error']}"
        echo(f"source {s['plugin']}: {state}")
        h = s["health"]
        if h:
            age = "-" if h["last_frame_age_s"] is None else f"{h['last_frame_age_s']:.3f} s"
            echo(f"  fps {h['fps']:.1f}, frames {h['n_frames']}, dropped {h['n_dropped']}, "
                 f"last frame age {age}")
        clamped = (s["info"] or {}).get("clamped")
        if clamped:
            for key, change in clamped.items():
                echo(f"  clamped {key}: asked {change['requested']}, got {change['actual']}")


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document.")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="Also open the configured source and report its health.")
@click.option("--seconds", default=2.0, show_default=True, type=click.FloatRange(min=0.1),
              help="How long to read the configured source.")
def doctor(as_json: bool, config_path: Path | None, seconds: float) -> None:
    """List cameras, serial ports and plugin health; with --config, check the source."""
    host = get_host()
    cfg = None
    if config_path is not None:
        try:
            cfg = config_mod.load(config_path, host)
        except ConfigError as exc:
            fail_usage(str(exc))
    doc = collect(host, cfg, seconds)
    if as_json:
        emit_json(doc)
    else:
        _print_report(doc)
    failed = [s for s in doc["sources"] if not s["ok"]]
    if failed:
        fail_runtime(f"source {failed[0]['plugin']!r} is not working: {failed[0]['error']}")
