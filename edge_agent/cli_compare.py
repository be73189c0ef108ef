"""`edge-agent compare`: camera trajectory CSV against an EM CSV."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .cli import check_output, cli, emit_json, fail_runtime, fail_usage
from .compare import CompareInputError, compare, read_camera_csv, read_em_csv
from .kinematics import KinematicsParams


@cli.command("compare")
@click.option("--camera", required=True, type=click.Path(path_type=Path), help="Trajectory CSV.")
@click.option("--em", required=True, type=click.Path(path_type=Path), help="EM CSV.")
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--offset-s", type=float, help="t_em = t_cam + offset; estimated when omitted.")
@click.option("--json", "as_json", is_flag=True, help="Also print the result.")
def compare_cmd(camera: Path, em: Path, out: Path, offset_s: float | None, as_json: bool) -> None:
    """Camera kinematics against the EM reference: RMSE, MAE, r, bias, limits of agreement."""
    check_output(out, inputs=[camera, em])
    try:
        result = compare(read_camera_csv(camera), read_em_csv(em, KinematicsParams()), offset_s)
    except CompareInputError as exc:
        fail_usage(str(exc))
    try:
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        fail_runtime(f"{out}: cannot write: {exc.strerror or exc}")
    if as_json:
        emit_json(result)
    else:
        for key in ("aperture_mm", "wrist_speed_mm_s"):
            m = result[key]
            click.echo(f"{key:18} n={m['n']} rmse={m['rmse']} r={m['r']}")
        click.echo(f"offset_s = {result['offset_s']}")
