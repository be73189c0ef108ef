"""Model files that learned detectors load, provisioned once and never fetched at run time.

The weights are MediaPipe's palm-detection and hand-landmark models (Apache-2.0). They are not
committed to this repository and a detector never downloads anything: `edge-agent models
provision` takes the tflite files out of a `mediapipe` wheel, checks them against the sha256
constants in `provision.py`, converts them to ONNX with our own converter and writes them,
with a manifest, to the models directory: `$EDGE_AGENT_DATA_DIR`, else
`$XDG_DATA_HOME/edge-agent/models`, i.e. `~/.local/share/edge-agent/models`. This module only
*locates* files (provisioning lives in `provision.py`), so a plugin deciding whether it is
available imports nothing heavy.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..types import PluginError

DATA_DIR_ENV = "EDGE_AGENT_DATA_DIR"
PROVISION_HINT = "run `edge-agent models provision`"

#: Every file a provisioned models directory holds, with what it is for.
CATALOG: dict[str, str] = {
    "palm_detection_lite.onnx": "palm detector, lite (onnx-hands)",
    "palm_detection_full.onnx": "palm detector, full (onnx-hands)",
    "hand_landmark_lite.onnx": "hand landmark model, lite (onnx-hands)",
    "hand_landmark_full.onnx": "hand landmark model, full (onnx-hands)",
    "palm_detection_lite.tflite": "original palm detector, lite (checked by sha256)",
    "palm_detection_full.tflite": "original palm detector, full (checked by sha256)",
    "hand_landmark_lite.tflite": "original hand landmark model, lite (checked by sha256)",
    "hand_landmark_full.tflite": "original hand landmark model, full (checked by sha256)",
}

MANIFEST = "manifest.json"

#: Version of the ONNX files provisioning writes (the converter of `tflite_to_onnx.py` and
#: the pixel-input fold of `pixel_input.py`): models written by another one are out of date.
CONVERTER_VERSION = 6


class ModelMissing(PluginError):
    """A model file is not in the models directory: the user has to provision first."""


def data_dir(override: str | Path | None = None) -> Path:
    """The models directory: an explicit override, else the environment, else the XDG default."""
    if override is not None:
        return Path(override).expanduser()
    env = os.environ.get(DATA_DIR_ENV)
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".local" / "share"
    return base / "edge-agent" / "models"


def model_path(name: str, directory: str | Path | None = None) -> Path:
    """Path of a provisioned model file; raises `ModelMissing` saying how to provision."""
    if name not in CATALOG:
        raise KeyError(f"unknown model file {name!r}; known: {', '.join(sorted(CATALOG))}")
    where = data_dir(directory)
    path = where / name
    if not path.is_file():
        hint = PROVISION_HINT if directory is None else f"{PROVISION_HINT[:-1]} --data-dir {where}`"
        raise ModelMissing(f"model {name} is not in {where}: {hint}")
    return path


def missing(names: list[str] | tuple[str, ...], directory: str | Path | None = None) -> list[str]:
    """Which of `names` are not provisioned (cheap: only checks that the files exist)."""
    where = data_dir(directory)
    return [n for n in names if not (where / n).is_file()]


def read_manifest(directory: str | Path | None = None) -> dict | None:
    """The models directory's manifest, or None when there is none or it is not one (not a JSON
    object, or its `files` not a table of names and hashes): provisioning then writes it again,
    and the files count as unknown."""
    try:
        manifest = json.loads((data_dir(directory) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict):
        return None
    files = manifest.get("files", {})
    if not (isinstance(files, dict) and all(isinstance(v, str) for v in files.values())):
        return None
    return manifest


def out_of_date(directory: str | Path | None = None) -> bool:
    """Whether the models directory was provisioned by another converter version (or has no
    manifest): its files would not be what this version's detectors expect."""
    return converter_version(directory) != CONVERTER_VERSION


def converter_version(directory: str | Path | None = None) -> int | None:
    """The converter version recorded in the manifest (None when there is no manifest)."""
    try:
        return int((read_manifest(directory) or {})["converter_version"])
    except (ValueError, KeyError, TypeError):
        return None
