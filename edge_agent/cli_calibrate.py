"""`edge-agent calibrate ...`: board intrinsics, laser-pointer calibration, sample collection
and the seed chapter's simulation (DESIGN §8, §10)."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import click

from .calibration import laser as laser_mod
from .cli import check_output, cli, emit_json, fail_runtime, fail_usage, get_host, store_errors


@cli.group()
def calibrate() -> None:
    """Camera intrinsics (chessboard/ChArUco) and laser-pointer hand-eye-workspace calibration."""


# -- shared helpers -----------------------------------------------------------------------------


def parse_size(text: str, option: str) -> tuple[int, int]:
    from .calibration.board import parse_pair

    pair = parse_pair(text)
    if pair is None or min(pair) < 1:
        fail_usage(f"{option} {text!r}: expected WxH with positive integers, e.g. 640x480")
    return pair


def parse_floats(text: str, option: str, n: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail_usage(f"{option} {text!r}: expected comma-separated numbers")
    if not values or (n is not None and len(values) != n) or not all(map(math.isfinite, values)):
        want = f"{n} comma-separated numbers" if n else "comma-separated numbers"
        fail_usage(f"{option} {text!r}: expected {want}")
    return values


def write_json(path: Path, doc: Any) -> None:
    """Write through a temporary file so a crash never leaves half a calibration behind."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        fail_runtime(f"{path}: cannot write: {exc.strerror or exc}")


def check_store(db: Path | None) -> None:
    """Before the calibration runs: a --db naming another application's file is bad input,
    and saying so after minutes of work would be late."""
    from .store import refuse_foreign

    if db is not None:
        with store_errors():
            refuse_foreign(db, create=True)


def store_calibration(db: Path, kind: str, data: dict[str, Any], name: str) -> int:
    from .store import Store, StoreError

    try:
        with Store(db) as store:
            return store.add_calibration(kind, data, name=name)
    except (StoreError, OSError) as exc:
        fail_runtime(f"{db}: cannot store the calibration: {exc}")


# -- laser --------------------------------------------------------------------------------------


@calibrate.command("laser")
@click.argument("samples_csv", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--image-size", required=True, help="Image width and height, WxH.")
@click.option("--out", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Result JSON (DESIGN §10).")
@click.option("--principal-point", default=None,
              help="U,V: fix the principal point (with one plane it defaults to the image centre).")
@click.option("--distortion", type=click.Choice(laser_mod.DISTORTION_MODES), default="none",
              show_default=True, help="Distortion terms to estimate.")
@click.option("--db", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also store the result in this database (calibrations table, kind 'laser').")
@click.option("--name", default="", help="Name stored with the calibration (default: file stem).")
@click.option("--json", "as_json", is_flag=True, help="Print the result JSON.")
def laser(samples_csv: Path, image_size: str, out: Path, principal_point: str | None,
          distortion: str, db: Path | None, name: str, as_json: bool) -> None:
    """Laser-pointer hand-eye-workspace and camera calibration from a samples CSV."""
    size = parse_size(image_size, "--image-size")
    pp = tuple(parse_floats(principal_point, "--principal-point", 2)) if principal_point else None
    check_output(out, inputs=[samples_csv, db], make_parents=True)
    check_store(db)
    try:
        samples = laser_mod.read_samples_csv(samples_csv, size)
        result = laser_mod.calibrate(samples, size, principal_point=pp, distortion=distortion)
    except (laser_mod.SamplesFileError, laser_mod.LaserCalibrationError) as exc:
        fail_usage(str(exc))
    doc = result.to_json()
    write_json(out, doc)
    if db is not None:
        store_calibration(db, "laser", doc, name or out.stem)
    if as_json:
        emit_json(doc)
        return
    _print_laser_summary(doc)
    for w in doc["warnings"]:
        click.echo(f"warning: {w}", err=True)


def _print_laser_summary(doc: dict[str, Any]) -> None:
    r, s = doc["refined"], doc["sigma"]
    click.echo(f"{doc['n_samples']} samples on {doc['n_planes']} plane(s): "
               f"reprojection RMS {doc['rms_px']:.3f} px")
    click.echo(f"  fu, fv      {r['fu']:.2f} ± {s['fu']:.2f}, {r['fv']:.2f} ± {s['fv']:.2f} px")
    click.echo(f"  u0, v0      {r['u0']:.2f} ± {s['u0']:.2f}, {r['v0']:.2f} ± {s['v0']:.2f} px")
    click.echo("  camera      angles " + ", ".join(
        f"{a:.2f} ± {e:.2f}" for a, e in zip(r["cam_euler_deg"], s["cam_euler_deg"])) + " deg")
    click.echo("              centre " + ", ".join(
        f"{a:.1f} ± {e:.1f}" for a, e in zip(r["cam_t_mm"], s["cam_t_mm"])) + " mm")
    click.echo("  laser       angles " + ", ".join(
        f"{a:.2f} ± {e:.2f}" for a, e in zip(r["laser_angles_deg"], s["laser_angles_deg"]))
        + " deg, origin " + ", ".join(f"{a:.1f}" for a in r["laser_o_mm"]) + " mm")
    for label, a, e in zip(doc["plane_labels"], r["planes_a_mm"], s["planes_a_mm"]):
        click.echo(f"  plane {label:<6d}" + ", ".join(f"{v:.1f} ± {w:.1f}" for v, w in zip(a, e))
                   + " mm")
    for f in doc["fixed"]:
        click.echo(f"  fixed {f['name']} = {f['value']:g}: {f['reason']}")


@calibrate.command("laser-simulate")
@click.option("--trials", default=100, show_default=True, type=click.IntRange(1),
              help="Independent trials per noise level.")
@click.option("--noise", default="0,0.5,1,1.5,2", show_default=True,
              help="Pixel noise levels (standard deviation, px).")
@click.option("--planes", default="1,2", show_default=True, help="Plane counts to simulate (1, 2).")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed.")
@click.option("--json", "as_json", is_flag=True, help="Print the table as JSON.")
def laser_simulate(trials: int, noise: str, planes: str, seed: int, as_json: bool) -> None:
    """The seed chapter's simulation (Figure 6-7): relative errors of fu, rotation and
    translation, closed form and refined, one and two planes, 80 samples each."""
    from .calibration import laser_sim

    levels = parse_floats(noise, "--noise")
    if any(v < 0 for v in levels):
        fail_usage(f"--noise {noise!r}: noise levels must be >= 0")
    counts = [int(v) for v in parse_floats(planes, "--planes")]
    if any(c not in laser_sim.ORIENTATIONS for c in counts):
        fail_usage(f"--planes {planes!r}: the seed's simulation has 1 or 2 planes")
    stats = []
    for n_planes in counts:
        for level in levels:
            stats.append(laser_sim.run_trials(n_planes, level, trials, seed=seed))
            if not as_json:
                click.echo(f"  {n_planes} plane(s), noise {level:g} px: done", err=True)
    if as_json:
        emit_json([s.as_dict() for s in stats])
        return
    click.echo("Mean relative errors (%) over "
               f"{trials} trials; 80 samples per trial (seed chapter, Figure 6-7)")
    click.echo(laser_sim.format_table(stats))
    click.echo("fu sd/σ: RMS error of the refined fu over the RMS of its reported sigma "
               "(1 = the sigmas match the spread).")


# -- chessboard / ChArUco -----------------------------------------------------------------------


@calibrate.command("chessboard")
@click.option("--images", "images_glob", default=None, help="Glob of board images.")
@click.option("--pattern", required=True,
              help="CxR: inner corners of a chessboard, or squares of a ChArUco board.")
@click.option("--square-mm", required=True, type=float, help="Square side, mm.")
@click.option("--out", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Camera calibration JSON (DESIGN §8).")
@click.option("--charuco", is_flag=True, help="The board is a ChArUco board.")
@click.option("--dict", "dictionary", default="DICT_4X4_50", show_default=True,
              help="ArUco dictionary of the ChArUco board.")
@click.option("--marker-mm", type=float, default=None, help="ChArUco marker side, mm.")
@click.option("--table-image", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="An image of the board lying on the table: adds T_table_cam.")
@click.option("--source", "source_name", default=None,
              help="Grab views from this live source plugin instead of --images.")
@click.option("--config", "config_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Config whose [source] table gives the source's options.")
@click.option("--views", "target_views", default=15, show_default=True, type=click.IntRange(3),
              help="Live source: views to collect.")
@click.option("--min-coverage", default=0.6, show_default=True, type=click.FloatRange(0, 1),
              help="Live source: image fraction the boards must cover before stopping.")
@click.option("--max-frames", default=3000, show_default=True, type=click.IntRange(1),
              help="Live source: give up after this many frames.")
@click.option("--save-dir", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Live source: keep the accepted views as PNG files here.")
@click.option("--max-blur-px", default=5.0, show_default=True, type=float,
              help="Reject chessboard views whose edges are wider than this (px).")
@click.option("--db", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also store the calibration in this database (kind 'camera').")
@click.option("--name", default="", help="Name stored with the calibration (default: file stem).")
@click.option("--json", "as_json", is_flag=True, help="Print the calibration JSON.")
def chessboard(images_glob: str | None, pattern: str, square_mm: float, out: Path, charuco: bool,
               dictionary: str, marker_mm: float | None, table_image: Path | None,
               source_name: str | None, config_path: Path | None, target_views: int,
               min_coverage: float, max_frames: int, save_dir: Path | None, max_blur_px: float,
               db: Path | None, name: str, as_json: bool) -> None:
    """Camera intrinsics from board images (findChessboardCornersSB, calibrateCamera)."""
    from .calibration import board as board_mod

    try:
        cols, rows = board_mod.parse_pattern(pattern)
        spec = board_mod.BoardSpec(cols, rows, square_mm, charuco=charuco, marker_mm=marker_mm,
                                   dictionary=dictionary)
    except board_mod.BoardError as exc:
        fail_usage(str(exc))
    if (images_glob is None) == (source_name is None and config_path is None):
        fail_usage("give either --images GLOB or --source NAME / --config FILE")
    images = _image_files(images_glob)
    check_output(out, inputs=[table_image, config_path, db, *images], make_parents=True)
    check_store(db)
    detector = board_mod.Detector(spec)
    if images_glob is not None:
        if not images:
            fail_usage(f"--images {images_glob!r}: no files match")
        views, rejected, size = _views_from_images(images, spec, detector, max_blur_px)
    else:
        views, rejected, size = _views_from_source(source_name, config_path, spec, detector,
                                                   max_blur_px, target_views, min_coverage,
                                                   max_frames, save_dir)
    try:
        cal = board_mod.calibrate_views(views, size, rejected=rejected)
    except board_mod.BoardError as exc:
        fail_usage(str(exc))
    if images_glob is None and cal.coverage < min_coverage:
        cal.warnings.append(f"coverage {100 * cal.coverage:.0f}% is below the "
                            f"--min-coverage target {100 * min_coverage:.0f}%")
    doc = cal.to_json(spec)
    if table_image is not None:
        doc["T_table_cam"] = _table_pose(table_image, size, detector, cal)
    write_json(out, doc)
    if db is not None:
        store_calibration(db, "camera", doc, name or out.stem)
    if as_json:
        emit_json(doc)
    else:
        K = cal.K
        click.echo(f"{len(cal.views)} views ({len(cal.rejected)} rejected) of {spec.label}: "
                   f"RMS {cal.rms_px:.3f} px, coverage {100 * cal.coverage:.0f}%, "
                   f"pose diversity {cal.diversity_deg:.0f}°")
        click.echo(f"  fx, fy {K[0, 0]:.2f}, {K[1, 1]:.2f} px   cx, cy {K[0, 2]:.2f}, "
                   f"{K[1, 2]:.2f} px")
        click.echo("  dist k1, k2, p1, p2, k3 " + ", ".join(f"{v:.5f}" for v in cal.dist))
        for r in cal.rejected:
            click.echo(f"  rejected {r['image']}: {r['reason']}")
    for w in cal.warnings:
        click.echo(f"warning: {w}", err=True)


def _image_files(images_glob: str | None) -> list[Path]:
    import glob

    if images_glob is None:
        return []
    files = sorted(glob.glob(os.path.expanduser(images_glob), recursive=True))
    return [Path(f) for f in files if os.path.isfile(f)]


def _views_from_images(images: list[Path], spec, detector, max_blur_px: float):
    import cv2

    from .calibration import board as board_mod

    files = [str(f) for f in images]
    views, rejected, size = [], [], None
    for f in files:
        img = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected.append({"image": f, "reason": "cannot read image"})
            continue
        this = (img.shape[1], img.shape[0])
        if size is None:
            size = this
        elif this != size:
            rejected.append({"image": f, "reason": f"image size {this[0]}x{this[1]} differs "
                             f"from {size[0]}x{size[1]}"})
            continue
        det, why = detector.detect(img)
        why = why if det is None else board_mod.blur_reason(det, max_blur_px)
        if why:
            rejected.append({"image": f, "reason": why})
            continue
        views.append(board_mod.View(f, det))
    if size is None:
        fail_usage(f"--images {images_glob!r}: none of the {len(files)} files is a readable image")
    if not views:
        found = [r for r in rejected if not r["reason"].startswith("board not found")]
        if not found:
            fail_usage(f"{spec.label}: board not found in any of the {len(files)} images "
                       "(check --pattern: a chessboard counts inner corners)")
    return views, rejected, size


def _views_from_source(source_name, config_path, spec, detector, max_blur_px, target_views,
                       min_coverage, max_frames, save_dir):
    import cv2

    from .calibration import board as board_mod
    from .types import DeviceLost, SourceEnded

    source, label = _open_source(source_name, config_path)
    views, rejected, size, n_frames = [], [], None, 0
    timeouts = 0
    try:
        while n_frames < max_frames:
            try:
                frame = source.read(1.0)
            except SourceEnded:
                break
            except DeviceLost as exc:
                fail_runtime(f"source {label}: device lost: {exc}")
            if frame is None:
                timeouts += 1
                if timeouts >= 10:
                    fail_runtime(f"source {label}: no frame for 10 s")
                continue
            timeouts = 0
            n_frames += 1
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY) if frame.image.ndim == 3 \
                else frame.image
            size = size or (gray.shape[1], gray.shape[0])
            det, why = detector.detect(gray, live=True)
            if det is None or board_mod.blur_reason(det, max_blur_px):
                continue
            if not _is_new_view(det, views, size):
                continue
            view_name = f"{label}#{frame.seq}"
            if save_dir is not None:
                save_dir.mkdir(parents=True, exist_ok=True)
                path = save_dir / f"view_{len(views):03d}_seq{frame.seq}.png"
                cv2.imwrite(str(path), frame.image)
                view_name = str(path)
            views.append(board_mod.View(view_name, det))
            cov = board_mod.coverage(views, size)
            click.echo(f"view {len(views)}: coverage {100 * cov:.0f}%", err=True)
            if len(views) >= target_views and cov >= min_coverage:
                break
    finally:
        source.close()
    if not views:
        fail_usage(f"{spec.label}: board not found in any of the {n_frames} frames from source "
                   f"{label}")
    return views, rejected, size


def _is_new_view(det, views, size) -> bool:
    """A view adds information only if the board moved: mean corner displacement against every
    kept view of at least 5% of the image diagonal (either corner order)."""
    import numpy as np

    limit = 0.05 * math.hypot(*size)
    pts = det.image_points
    for v in views:
        other = v.detection.image_points
        if len(other) != len(pts):
            continue
        d = min(np.mean(np.linalg.norm(pts - other, axis=1)),
                np.mean(np.linalg.norm(pts - other[::-1], axis=1)))
        if d < limit:
            return False
    return True


def _open_source(source_name: str | None, config_path: Path | None):
    """The live source, with its options from the config's [source] table when that names
    it (only that table is read: a camera is calibrated before a recording config is whole)."""
    from .plugins import PluginUnavailable
    from .types import PluginContext, PluginError

    host = get_host()
    options: dict[str, Any] = {}
    base = Path.cwd()
    if config_path is not None:
        raw, where = _read_toml(config_path)
        base = config_path.resolve().parent
        table = raw.get("source")
        if source_name is None or (isinstance(table, dict) and table.get("plugin") == source_name):
            provider, options = _plugin_table(host, "source", table, "source", where)
            source_name = provider.name
    try:
        provider = host.get("source", source_name)
    except KeyError as exc:
        fail_usage(f"--source: {exc.args[0]}")
    missing = [k for k, o in provider.options.items() if o.required and k not in options]
    if missing:
        fail_usage(f"source {source_name!r} needs option {missing[0]!r}: give it in the "
                   "config's [source] table (--config)")
    ctx = PluginContext(config_dir=base, data_dir=base)
    try:
        source = provider.create(options, ctx)
        source.open()
    except PluginUnavailable as exc:
        fail_usage(str(exc))
    except (PluginError, OSError) as exc:
        fail_runtime(f"source {source_name}: {exc}")
    return source, source_name


def _table_pose(path: Path, size, detector, cal) -> list[list[float]]:
    import cv2

    from .calibration import board as board_mod

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        fail_usage(f"--table-image {path}: cannot read image")
    if (img.shape[1], img.shape[0]) != tuple(size):
        fail_usage(f"--table-image {path}: image size {img.shape[1]}x{img.shape[0]} differs "
                   f"from the calibration images ({size[0]}x{size[1]})")
    det, why = detector.detect(img)
    if det is None:
        fail_usage(f"--table-image {path}: {why}")
    try:
        return board_mod.table_pose(det, cal.K, cal.dist).tolist()
    except board_mod.BoardError as exc:
        fail_usage(str(exc))


# -- laser sample collection --------------------------------------------------------------------


@calibrate.command("laser-collect")
@click.option("--config", "config_path", required=True,
              type=click.Path(path_type=Path, dir_okay=False),
              help="Config with the camera ([source]) and the tracker on the laser ([[tracker]]).")
@click.option("--out", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Samples CSV (DESIGN §10).")
@click.option("--orientations", default=3, show_default=True, type=click.IntRange(2),
              help="Tool orientations per plane.")
@click.option("--planes", default=1, show_default=True, type=click.IntRange(1),
              help="Plane poses.")
@click.option("--tracker-index", default=0, show_default=True, type=click.IntRange(0),
              help="Which [[tracker]] table carries the laser's sensor.")
@click.option("--sensor", default=None,
              help="The laser's sensor (keypoint name or raw id; default: the first reporting).")
@click.option("--non-interactive", is_flag=True,
              help="Capture whenever the tool comes to rest at a new pose (scripted rigs).")
@click.option("--rest-s", default=0.5, show_default=True, type=click.FloatRange(0.01),
              help="The tool counts as at rest after this long within the tolerances.")
@click.option("--rest-mm", default=0.5, show_default=True, type=click.FloatRange(0, min_open=True),
              help="Position tolerance at rest (mm).")
@click.option("--rest-deg", default=0.3, show_default=True, type=click.FloatRange(0, min_open=True),
              help="Orientation tolerance at rest (degrees).")
@click.option("--step-timeout-s", default=60.0, show_default=True, type=click.FloatRange(1),
              help="Give up when a step takes longer.")
def laser_collect(config_path: Path, out: Path, orientations: int, planes: int,
                  tracker_index: int, sensor: str | None, non_interactive: bool, rest_s: float,
                  rest_mm: float, rest_deg: float, step_timeout_s: float) -> None:
    """Record laser-calibration samples (tool pose, spot pixel, plane), guiding the operator
    through the protocol: per orientation a start pose and pure translations along three
    directions, three positions each. Prompts go to stderr; press Enter to capture."""
    import sys

    from .calibration import collect as collect_mod
    from .types import DeviceLost, PluginContext, PluginError, SourceEnded

    check_output(out, inputs=[config_path], make_parents=True)
    host = get_host()
    raw, where = _read_toml(config_path)
    src_provider, src_options = _plugin_table(host, "source", raw.get("source"), "source", where)
    trackers = raw.get("tracker", [])
    if not isinstance(trackers, list) or tracker_index >= len(trackers):
        fail_usage(f"{where}: needs a [[tracker]] table number {tracker_index + 1} (the sensor "
                   "on the laser pointer)")
    trk_provider, trk_options = _plugin_table(host, "tracker", trackers[tracker_index],
                                              f"tracker[{tracker_index}]", where)
    det_table = raw.get("detector")
    configured = host.providers["detector"].get(det_table.get("plugin")) \
        if isinstance(det_table, dict) else None
    if configured is not None and "laser_spot" in configured.provides:
        det_provider, det_options = _plugin_table(host, "detector", det_table, "detector", where)
    else:
        try:
            det_provider, det_options = host.get("detector", "laser-spot"), {}
        except KeyError:
            fail_usage("no detector providing 'laser_spot' is installed (laser-spot plugin)")

    poses = collect_mod.PoseBuffer(sensor)
    errors: list[str] = []
    base = config_path.resolve().parent
    ctx = PluginContext(config_dir=base, data_dir=base, emit_sample=poses.on_sample,
                        emit_event=lambda e: errors.append(e.detail) if e.kind == "error" else None)

    def say(msg: str) -> None:
        click.echo(msg, err=True)

    def wait_enter() -> bool:
        return sys.stdin.readline() != ""

    try:
        source = src_provider.create(src_options, ctx)
        detector = det_provider.create(det_options, ctx)
        tracker = trk_provider.create(trk_options, ctx)
    except Exception as exc:  # noqa: BLE001 - a plugin refusing its options is shown as is
        fail_usage(f"{where}: {exc}")
    writer = None
    try:
        source.open()
        tracker.start()
        deadline = time.monotonic() + 5.0
        while poses.latest_t_ns() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if poses.latest_t_ns() is None:
            seen = f" (sensors seen: {', '.join(sorted(poses.seen))})" if poses.seen else ""
            fail_runtime(f"tracker {trk_provider.name}: no samples for the laser's sensor within "
                         f"5 s{seen}" + (f"; {errors[-1]}" if errors else ""))
        writer = collect_mod.SamplesWriter(out)
        collector = collect_mod.Collector(
            source, detector, poses, say=say, wait_enter=None if non_interactive else wait_enter,
            rest_s=rest_s, tol_mm=rest_mm, tol_deg=rest_deg, step_timeout_s=step_timeout_s)
        n = collector.run(collect_mod.protocol_steps(planes, orientations), writer)
    except (collect_mod.CollectError, SourceEnded, DeviceLost, PluginError, OSError) as exc:
        kept = f"; {writer.n} samples kept in {out}" if writer else ""
        if isinstance(exc, (SourceEnded, DeviceLost)):
            fail_runtime(f"source {src_provider.name} ended: {exc or type(exc).__name__}{kept}")
        fail_runtime(f"{exc}{kept}")
    finally:
        if writer is not None:
            writer.close()
        tracker.close()
        source.close()
    size = collector.image_size
    click.echo(f"{n} samples written to {out}")
    if size:
        click.echo(f"next: edge-agent calibrate laser {out} --image-size {size[0]}x{size[1]} "
                   f"--out laser.json")


def _read_toml(path: Path) -> tuple[dict[str, Any], str]:
    from . import config as config_mod

    try:
        return config_mod.read_toml(path), str(path)
    except config_mod.ConfigError as exc:
        fail_usage(str(exc))


def _plugin_table(host, kind: str, table: Any, label: str, where: str):
    """Validate one plugin table as the config loader does, without requiring the rest of a
    recording config (no camera calibration exists yet when the laser is calibrated)."""
    from . import config as config_mod

    if not isinstance(table, dict):
        fail_usage(f"{where}: needs a [{label}] table")
    try:
        choice = config_mod.plugin_table(table, kind, label, host, where)
    except config_mod.ConfigError as exc:
        fail_usage(str(exc))
    # an unavailable plugin is refused by Provider.create, where the callers report it
    return host.get(kind, choice.plugin), choice.options
