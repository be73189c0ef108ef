"""`edge-agent models provision|list`: the one set-up step that fetches learned models."""

from __future__ import annotations

from pathlib import Path

import click

from . import models
from .cli import cli, emit_json, fail_runtime, fail_usage


@cli.group("models")
def models_group() -> None:
    """Provision and list the learned models (MediaPipe hand models as ONNX)."""


@models_group.command("provision")
@click.option("--from-wheel", "from_wheel", type=click.Path(path_type=Path, dir_okay=False),
              help="Take the tflite files from this mediapipe wheel (≤ 0.10.21) instead of an "
                   "installed mediapipe or a pip download.")
@click.option("--data-dir", "directory", type=click.Path(path_type=Path, file_okay=False),
              help=f"Models directory (default: ${models.DATA_DIR_ENV} or "
                   "~/.local/share/edge-agent/models).")
@click.option("--force", is_flag=True, help="Convert and write again even if up to date.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document.")
def provision_cmd(from_wheel: Path | None, directory: Path | None, force: bool,
                  as_json: bool) -> None:
    """Fetch MediaPipe's hand models, check their sha256, convert them to ONNX and store them.

    Uses, in order: --from-wheel, an installed mediapipe that still ships the models, or
    `pip download --no-deps mediapipe==0.10.21`. Running it again is a no-op when the stored
    files match the manifest.
    """
    from .models.provision import ProvisionError, provision

    def log(msg: str) -> None:
        if not as_json:
            click.echo(msg, err=True)

    try:
        result = provision(directory=directory, from_wheel=from_wheel, force=force, log=log)
    except ProvisionError as exc:
        (fail_usage if exc.usage else fail_runtime)(str(exc))
    if as_json:
        emit_json(result.as_json())
    elif result.up_to_date:
        click.echo(f"models up to date in {result.data_dir}")
    else:
        click.echo(f"provisioned {len(result.files)} files in {result.data_dir} "
                   f"(from {result.source})")


@models_group.command("list")
@click.option("--data-dir", "directory", type=click.Path(path_type=Path, file_okay=False),
              help=f"Models directory (default: ${models.DATA_DIR_ENV} or "
                   "~/.local/share/edge-agent/models).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document.")
def list_cmd(directory: Path | None, as_json: bool) -> None:
    """Every model file: whether it is present and intact, its size and what it is for."""
    from .models.provision import check

    where = models.data_dir(directory)
    manifest = models.read_manifest(where) or {}
    state = check(where, manifest)
    rows = []
    for name, purpose in models.CATALOG.items():
        path = where / name
        rows.append({"name": name, "state": state[name], "path": str(path),
                     "bytes": path.stat().st_size if path.is_file() else None,
                     "sha256": manifest.get("files", {}).get(name), "purpose": purpose})
    if as_json:
        emit_json({"data_dir": str(where), "source": manifest.get("source"), "models": rows})
        return
    click.echo(f"models directory: {where}")
    for r in rows:
        size = f"{r['bytes'] / 1e6:6.2f} MB" if r["bytes"] is not None else "      -  "
        click.echo(f"  {r['name']:28} {r['state']:9} {size}  {r['purpose']}")
    if any(s != "ok" for s in state.values()):
        click.echo(f"  → {models.PROVISION_HINT}")
