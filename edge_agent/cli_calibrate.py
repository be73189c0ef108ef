"""`edge-agent calibrate ...`: board intrinsics, laser-pointer calibration, sample collection
and the seed chapter's simulation (DESIGN §8, §10)."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import click

from .calibration import laser as laser_mod
from .cli import cli, emit_json, fail_runtime, fail_usage, get_host


@cli.group()
def calibrate() -> None:
    """Camera intrinsics (chessboard/ChArUco) and laser-pointer hand-eye-workspace calibration."""


# -- shared helpers -----------------------------------------------------------------------------


def parse_size(text: str, option: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        fail_usage(f"{option} {text!r}: expected WxH with positive integers, e.g. 640x480")
    return int(m.group(1)), int(m.group(2))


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        fail_runtime(f"{path}: cannot write: {exc.strerror or exc}")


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
    try:
        samples = laser_mod.read_samples_csv(samples_csv)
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
    for k, (a, e) in enumerate(zip(r["planes_a_mm"], s["planes_a_mm"])):
        click.echo(f"  plane {k + 1}     " + ", ".join(f"{v:.1f} ± {w:.1f}" for v, w in zip(a, e))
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
