"""Recording commands: record, demo, process, sessions, export."""

from __future__ import annotations

import csv
import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import click
import numpy as np

from . import config as config_mod
from . import kinematics as kin
from .cli import (apply_config_log_level, check_output, check_outputs_differ, cli, emit_json,
                  fail_runtime, fail_usage, get_host, store_errors)
from .config import Config, ConfigError
from .export import session_export
from .plugins import PluginHost, PluginUnavailable, call_plugin
from .recorder import Recorder, RecorderError, TrialResult
from .store import Store
from .systemd import Notifier
from .types import CLINICAL_POINTS, PluginContext, PluginError, SourceEnded, canonical_name


def _load_config(path: Path) -> Config:
    try:
        cfg = config_mod.load(path, get_host())
    except ConfigError as exc:
        fail_usage(str(exc))
    apply_config_log_level(cfg.log_level)
    return cfg


def run_recorder(config: Config, host: PluginHost, *, on_ready: Callable[[], None] | None = None,
                 **options: Any) -> list[TrialResult]:
    """Record with SIGTERM/SIGINT ending the current trial cleanly and SIGUSR1 giving a GO cue.

    Until the recorder is ready, a plugin error means a plugin refused its configured options
    or is not installed: bad config, exit 2. Once it records, a plugin failing (a detector
    raising mid-trial) is a runtime failure, exit 1."""
    ready = threading.Event()

    def mark_ready() -> None:
        ready.set()
        if on_ready is not None:
            on_ready()

    recorder = Recorder(config, host, on_ready=mark_ready, **options)
    previous = {}
    handlers = {signal.SIGTERM: lambda *_: recorder.request_stop(),
                signal.SIGINT: lambda *_: recorder.request_stop(),
                signal.SIGUSR1: lambda *_: recorder.cue_go()}
    for sig, handler in handlers.items():
        previous[sig] = signal.signal(sig, handler)
    try:
        with store_errors():  # a foreign or corrupt store path is bad config, before any device
            return recorder.run()
    except (PluginError, PluginUnavailable) as exc:
        (fail_runtime if ready.is_set() else fail_usage)(str(exc))
    except RecorderError as exc:
        fail_runtime(str(exc))
    except OSError as exc:
        fail_runtime(f"{exc}")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@cli.command()
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path),
              help="TOML config (DESIGN §8).")
def record(config_path: Path) -> None:
    """Headless recording as configured. SIGTERM ends the current trial cleanly; SIGUSR1 cues GO."""
    cfg = _load_config(config_path)
    systemd = Notifier()
    try:
        results = run_recorder(cfg, get_host(), on_ready=systemd.ready, on_tick=systemd.heartbeat)
    finally:
        systemd.stopping()
    _print_results(results)


def _print_results(results: list[TrialResult], truth: list[dict] | None = None) -> None:
    cols = ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "peak_aperture_mm")
    click.echo(f"{'trial':>5} {'status':10} {'frames':>6} {'drop':>4} " +
               " ".join(f"{c:>18}" for c in cols))
    for i, r in enumerate(results):
        vals = []
        for c in cols:
            v = r.metrics.get(c)
            s = "-" if v is None else f"{v:.3f}"
            if truth and i < len(truth) and truth[i].get(c) is not None and v is not None:
                s += f" ({100 * (v - truth[i][c]) / truth[i][c]:+.1f}%)"
            vals.append(f"{s:>18}")
        click.echo(f"{r.index:>5} {r.status:10} {r.n_frames:>6} {r.n_dropped:>4} " + " ".join(vals))


# -- demo -------------------------------------------------------------------------------------


@cli.command()
@click.option("--workdir", type=click.Path(path_type=Path), default=Path("edge-agent-demo"),
              show_default=True, help="Where the database, videos and report go.")
@click.option("--trials", type=click.IntRange(1, 50), default=5, show_default=True)
@click.option("--detector", default="color-markers", show_default=True,
              help="Detector plugin for the synthetic session.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON document.")
def demo(workdir: Path, trials: int, detector: str, as_json: bool) -> None:
    """One full synthetic session on the embedded default and a short summary."""
    from .demo import run_demo

    check_output(workdir, directory=True, make_parents=True)
    try:
        with store_errors():
            report = run_demo(workdir, get_host(), trials=trials, detector=detector)
    except (ConfigError, PluginUnavailable) as exc:  # an unknown or unprovisioned detector
        fail_usage(str(exc))
    except (RecorderError, PluginError) as exc:
        fail_runtime(str(exc))
    missing = trials - len(report["results"])
    if as_json:
        emit_json({k: v for k, v in report.items() if k != "results"})
    else:
        _print_demo(report)
    if missing:
        fail_runtime(f"{missing} of {trials} trials were not recorded: their GO cue was not "
                     "received (on an overloaded machine the agent may start after the first "
                     f"cue); the session is in {report['db']}")


def _print_demo(report: dict[str, Any]) -> None:
    _print_results(report["results"], report["truth"])
    for t in report["trials"]:
        em = t["camera_vs_em"]
        if em:
            click.echo(f"trial {t['index']}: GO {t['go_error_ms']:+.2f} ms from the true cue; "
                       f"camera vs EM: aperture RMSE {em['aperture_mm']['rmse']:.2f} mm, "
                       f"wrist speed RMSE {em['wrist_speed_mm_s']['rmse']:.1f} mm/s "
                       f"(r = {em['wrist_speed_mm_s']['r']:.3f})")
    click.echo(f"database: {report['db']}")
    click.echo(f"report:   {report['report_dir']}")


# -- process ----------------------------------------------------------------------------------


@cli.command()
@click.argument("video", type=click.Path(path_type=Path))
@click.option("--detector", required=True)
@click.option("--estimator", required=True)
@click.option("--calibration", type=click.Path(path_type=Path),
              help="Camera calibration JSON (DESIGN §8) for the estimator.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Trajectory CSV.")
@click.option("--keypoints-out", type=click.Path(path_type=Path),
              help="Also write frame,t_s,name,u_px,v_px,confidence.")
def process(video: Path, detector: str, estimator: str, calibration: Path | None, out: Path,
            keypoints_out: Path | None) -> None:
    """Offline processing of a video into the trajectory CSV."""
    if not video.exists():
        fail_usage(f"{video}: no such file")
    # the recorded video, its timestamps (DESIGN §8) and the calibration must survive
    inputs = [video, video.with_suffix(".timestamps.csv"),
              video.with_name(video.name + ".timestamps.csv"), calibration]
    for path in (out, keypoints_out):
        if path is not None:
            check_output(path, inputs=inputs)
    check_outputs_differ(out, keypoints_out)
    host = get_host()
    raw: dict[str, Any] = {
        "source": {"plugin": "file", "path": str(video.resolve())},
        "detector": {"plugin": detector},
        "estimator": {"plugin": estimator},
    }
    est = host.providers["estimator"].get(estimator)
    if calibration is not None:
        if not calibration.exists():
            fail_usage(f"{calibration}: no such calibration file")
        if est is not None and "calibration" not in est.options:
            fail_usage(f"estimator {estimator!r} takes no calibration")
        raw["estimator"]["calibration"] = str(calibration.resolve())
    elif est is not None and "calibration" in est.options and est.options["calibration"].required:
        fail_usage(f"estimator {estimator!r} needs --calibration CAL.json (a camera calibration)")
    try:
        cfg = config_mod.parse(raw, host, base_dir=Path.cwd())
        ctx = PluginContext(config_dir=Path.cwd(), data_dir=out.parent)
        source = host.get("source", "file").create(cfg.source.options, ctx)
        det = host.get("detector", detector).create(cfg.detector.options, ctx)
        est = host.get("estimator", estimator).create(cfg.estimator.options, ctx)
        source.open()
    except ConfigError as exc:
        fail_usage(str(exc))
    except (PluginError, PluginUnavailable) as exc:
        fail_usage(str(exc))
    rows, kp_rows = [], []
    try:
        while True:
            try:
                frame = source.read(5.0)
            except SourceEnded:
                break
            if frame is None:
                fail_runtime(f"{video}: no frame within 5 s")
            kps = call_plugin("detector", detector, det.detect, frame)
            pts = call_plugin("estimator", estimator, est.estimate, kps, frame)
            t_s = frame.t_ns / 1e9
            for k in kps.points.values():
                kp_rows.append([frame.seq, f"{t_s:.6f}", canonical_name(k.name), f"{k.u_px:.3f}",
                                f"{k.v_px:.3f}", f"{k.confidence:.4f}"])
            by_name = {canonical_name(p.name): p for p in pts.points.values()}
            rows.append((frame.seq, t_s, [by_name.get(n) for n in CLINICAL_POINTS]))
    except PluginError as exc:
        # on the first frame it is the input a plugin refuses (a calibration for another
        # image size, none where one is needed): bad input; later it is a runtime failure
        (fail_runtime if rows else fail_usage)(str(exc))
    finally:
        source.close()
    if not rows:
        fail_usage(f"{video}: no frames could be read")
    try:
        write_trajectory(out, rows, cfg.kinematics)
        if keypoints_out is not None:
            with open(keypoints_out, "w", newline="", encoding="ascii") as f:
                w = csv.writer(f)
                w.writerow(["frame", "t_s", "name", "u_px", "v_px", "confidence"])
                w.writerows(kp_rows)
    except OSError as exc:
        fail_runtime(f"{exc.filename or out}: cannot write: {exc.strerror or exc}")
    click.echo(f"{len(rows)} frames -> {out}", err=True)


def write_trajectory(out: Path, rows: list, params: kin.KinematicsParams) -> None:
    """Trajectory CSV (DESIGN §8): raw points per frame, filtered aperture and wrist speed."""
    t_s = np.array([r[1] for r in rows])
    arrays = {n: np.array([[p.x_mm, p.y_mm, p.z_mm] if p else [np.nan] * 3 for p in
                           (r[2][i] for r in rows)]) for i, n in enumerate(CLINICAL_POINTS)}
    k = kin.compute(t_s, arrays["thumb_tip"], arrays["index_tip"], arrays["wrist"], params)
    aperture = kin.sample_at(k.t_s, k.aperture_mm, t_s, clamp=True)
    speed = kin.sample_at(k.t_s, k.wrist_speed_mm_s, t_s, clamp=True)
    header = ["frame", "t_s"] + [f"{n}_{a}_mm" for n in CLINICAL_POINTS for a in "xyz"] + \
        ["aperture_mm", "wrist_speed_mm_s"]
    fmt = lambda v: "" if v is None or not np.isfinite(v) else f"{v:.3f}"
    with open(out, "w", newline="", encoding="ascii") as f:
        w = csv.writer(f)
        w.writerow(header)
        for i, (frame, t, _) in enumerate(rows):
            pos = [fmt(arrays[n][i][a]) for n in CLINICAL_POINTS for a in range(3)]
            w.writerow([frame, f"{t:.6f}"] + pos + [fmt(aperture[i]), fmt(speed[i])])


# -- sessions / export ------------------------------------------------------------------------


@contextmanager
def _reading(db: Path) -> Iterator[Store]:
    """The store of a read-only command. A database that is not ours or corrupt is bad input
    (exit 2) whether it shows at the open or in a query (a corrupt page); a disk that is
    full, read-only or failing is a runtime failure (exit 1)."""
    with store_errors(), Store(db, create=False) as store:
        yield store


@cli.command()
@click.option("--db", required=True, type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True)
def sessions(db: Path, as_json: bool) -> None:
    """List sessions."""
    with _reading(db) as store:
        rows = store.sessions()
    if as_json:
        emit_json([{k: r[k] for k in ("id", "subject", "started_utc", "n_trials")} for r in rows])
        return
    for r in rows:
        click.echo(f"{r['id']:>4}  {r['started_utc']}  {r['subject']:12} {r['n_trials']} trials")


@cli.command()
@click.option("--db", required=True, type=click.Path(path_type=Path))
@click.option("--session", "session_id", required=True, type=int)
@click.option("--format", "fmt", default="json", show_default=True)
@click.option("--out", required=True, type=click.Path(path_type=Path))
def export(db: Path, session_id: int, fmt: str, out: Path) -> None:
    """Export a session (json: the DESIGN §8 document)."""
    host = get_host()
    if fmt not in host.providers["exporter"]:
        fail_usage(f"unknown export format {fmt!r} (available: {', '.join(host.names('exporter'))})")
    # a format may write one file or a folder of them; neither may land on the database
    check_output(out, inputs=[db, db.with_name(db.name + "-wal")], directory=None)
    with _reading(db) as store:
        doc = session_export(store, session_id)
    exporter = host.get("exporter", fmt).create({}, PluginContext(config_dir=Path.cwd(),
                                                                  data_dir=out.parent))
    try:
        exporter.export(doc, out)
    except OSError as exc:
        fail_runtime(f"{out}: {exc}")
    click.echo(f"session {session_id} -> {out}", err=True)
