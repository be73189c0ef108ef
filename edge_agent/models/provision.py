"""Provisioning: MediaPipe's hand models out of a `mediapipe` wheel, checked, converted, stored.

The tflite files ship inside the `mediapipe` wheels up to 0.10.21 (Apache-2.0) under
`mediapipe/modules/`; their bytes are identical from 0.10.14 to 0.10.21, so the sha256 constants
below pin the *content*, whichever of those wheels they came from. Where from, in order:
an explicit `--from-wheel`, an installed `mediapipe` that still carries them (read from its
package folder, never imported), else `pip download --no-deps mediapipe==0.10.21` into a
temporary folder (the one step that needs PyPI; nothing is fetched at run time).

The result is idempotent: `manifest.json` records the sha256 of every file written and the
converter version, and a second run that finds them intact does nothing.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import CATALOG, CONVERTER_VERSION, MANIFEST, data_dir, read_manifest
from .pixel_input import fold_pixel_input, take_image_bytes
from .tflite_to_onnx import convert

MEDIAPIPE_VERSION = "0.10.21"
WHEEL_PREFIX = "mediapipe/modules/"

#: name -> (path inside the wheel below mediapipe/modules/, sha256 of the bytes). Computed from
#: the 0.10.21 wheel and checked identical in the 0.10.14 wheel.
SOURCES: dict[str, tuple[str, str]] = {
    "palm_detection_lite.tflite": (
        "palm_detection/palm_detection_lite.tflite",
        "e9a4aaddf90dda56a87235303cf00e4c2d3fb28725f68fd88772997dac905c18"),
    "palm_detection_full.tflite": (
        "palm_detection/palm_detection_full.tflite",
        "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54"),
    "hand_landmark_lite.tflite": (
        "hand_landmark/hand_landmark_lite.tflite",
        "048edd3645c9bf7397d19a9f6e3a42957d6e414c9bea6598030a2e9b624156e6"),
    "hand_landmark_full.tflite": (
        "hand_landmark/hand_landmark_full.tflite",
        "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3"),
}

#: Output tensor names, in the models' output order (MediaPipe's graphs split them so:
#: hand_landmark_cpu.pbtxt ranges 0..3 = landmarks, hand flag, handedness, world landmarks).
OUTPUT_NAMES = {
    "palm_detection": ["regressors", "classificators"],
    "hand_landmark": ["landmarks", "hand_presence", "handedness", "world_landmarks"],
}

#: The ONNX models take the crop as OpenCV writes it, (1, H, W, 3) BGR bytes: the models' own
#: RGB-in-[0, 1] normalisation is folded into their first convolution, which onnxruntime
#: feeds straight from the channels-last bytes, so the detector converts nothing.
INPUT_LAYOUT = "nchw"  # what the fold needs; `take_image_bytes` then puts channels last
PIXEL_SCALE = 1.0 / 255.0


class ProvisionError(Exception):
    """Provisioning cannot go on; `usage` tells bad input (exit 2) from a runtime failure."""

    def __init__(self, message: str, *, usage: bool = False) -> None:
        super().__init__(message)
        self.usage = usage


@dataclass
class Result:
    data_dir: Path
    source: str
    up_to_date: bool
    files: dict[str, str] = field(default_factory=dict)  # name -> sha256

    def as_json(self) -> dict:
        return {"data_dir": str(self.data_dir), "source": self.source,
                "up_to_date": self.up_to_date, "files": self.files}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check(directory: Path, manifest: dict | None = None) -> dict[str, str]:
    """State of every catalogue file: "ok", "missing", "modified" (sha256 differs) or "unknown".

    `manifest` is the directory's, when the caller has read it already.
    """
    if manifest is None:
        manifest = read_manifest(directory)
    recorded = (manifest or {}).get("files", {})
    state = {}
    for name in CATALOG:
        path = directory / name
        if not path.is_file():
            state[name] = "missing"
        elif name not in recorded:
            state[name] = "unknown"
        else:
            state[name] = "ok" if file_sha256(path) == recorded[name] else "modified"
    return state


def _is_intact(directory: Path, manifest: dict | None) -> bool:
    """The manifest is this converter's and every file it records is unchanged."""
    if not manifest or manifest.get("converter_version") != CONVERTER_VERSION:
        return False
    return all(s == "ok" for s in check(directory, manifest).values())


def provision(*, directory: Path | None = None, from_wheel: Path | None = None,
              force: bool = False, log: Callable[[str], None] = lambda msg: None) -> Result:
    """Make the models directory complete; returns what it found or wrote."""
    directory = data_dir(directory)
    # the manifest is read, and the files hashed, once per call
    manifest = None if force else read_manifest(directory)
    intact = _is_intact(directory, manifest)
    if intact and from_wheel is None:
        return Result(directory, manifest.get("source", ""), True, manifest["files"])

    if from_wheel is not None:
        originals, source = _from_wheel(Path(from_wheel)), f"wheel {Path(from_wheel).name}"
    else:
        found = _from_installed()
        if found is not None:
            originals, source = found
        else:
            log(f"downloading mediapipe=={MEDIAPIPE_VERSION} (wheel only, no dependencies)")
            originals, source = _from_download(log)

    if intact and all(manifest["files"].get(n) == sha256(d) for n, d in originals.items()):
        # made from these very originals, and every file intact
        return Result(directory, manifest.get("source", source), True, manifest["files"])

    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ProvisionError(f"cannot create models directory {directory}: "
                             f"{exc.strerror or exc}") from None
    written: dict[str, bytes] = dict(originals)
    for name, data in originals.items():
        stem = name.removesuffix(".tflite")
        family = stem.rsplit("_", 1)[0]
        log(f"converting {name}")
        try:
            model = take_image_bytes(fold_pixel_input(
                convert(data, output_names=OUTPUT_NAMES[family], input_names=["input"],
                        graph_name=stem, input_layout=INPUT_LAYOUT),
                input_name="input", scale=PIXEL_SCALE, reverse_channels=True),
                input_name="input")
        except ValueError as exc:  # UnsupportedModel or no fold: only if the pinned bytes changed
            raise ProvisionError(f"{name}: {exc}") from None
        written[f"{stem}.onnx"] = model.SerializeToString()

    files = {}
    for name, data in written.items():
        _write_atomic(directory / name, data)
        files[name] = sha256(data)
    manifest = {"format": 1, "converter_version": CONVERTER_VERSION, "source": source,
                "files": files}
    _write_atomic(directory / MANIFEST,
                  (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return Result(directory, source, False, files)


def _verify(name: str, data: bytes, where: str) -> bytes:
    expected = SOURCES[name][1]
    got = sha256(data)
    if got != expected:
        raise ProvisionError(f"{where}: {name} has sha256 {got}, expected {expected} "
                             f"(not the MediaPipe 0.10.14–0.10.21 model; refusing to use it)")
    return data


def _from_wheel(path: Path) -> dict[str, bytes]:
    if not path.is_file():
        raise ProvisionError(f"{path}: no such wheel file", usage=True)
    try:
        with zipfile.ZipFile(path) as wheel:
            members = set(wheel.namelist())
            out = {}
            for name, (member, _) in SOURCES.items():
                full = WHEEL_PREFIX + member
                if full not in members:
                    raise ProvisionError(
                        f"{path}: {full} is not in this wheel (the models ship in mediapipe "
                        f"wheels up to {MEDIAPIPE_VERSION})", usage=True)
                out[name] = _verify(name, wheel.read(full), str(path))
    except zipfile.BadZipFile:
        raise ProvisionError(f"{path}: not a wheel (zip) file", usage=True) from None
    except ProvisionError as exc:
        exc.usage = True  # whatever is wrong, it is wrong with the file the user gave
        raise
    return out


def _from_installed() -> tuple[dict[str, bytes], str] | None:
    """The models from an installed mediapipe's package folder, if it still ships them."""
    try:
        spec = importlib.util.find_spec("mediapipe")
    except (ImportError, ValueError):  # a half-removed install: treat as absent
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        base = Path(root) / "modules"
        paths = {name: base / member for name, (member, _) in SOURCES.items()}
        if all(p.is_file() for p in paths.values()):
            data = {name: p.read_bytes() for name, p in paths.items()}
            if all(sha256(d) == SOURCES[n][1] for n, d in data.items()):
                return data, f"installed mediapipe at {root}"
    return None


def _from_download(log: Callable[[str], None]) -> tuple[dict[str, bytes], str]:
    with tempfile.TemporaryDirectory(prefix="edge-agent-mediapipe-") as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
               f"mediapipe=={MEDIAPIPE_VERSION}", "--python-version", "3.11",
               "--only-binary=:all:", "-d", tmp]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise ProvisionError(f"pip download of mediapipe=={MEDIAPIPE_VERSION} failed: "
                                 f"{exc}") from None
        wheels = sorted(Path(tmp).glob("mediapipe-*.whl"))
        if proc.returncode != 0 or not wheels:
            last = (proc.stderr.strip().splitlines() or ["no wheel was downloaded"])[-1]
            raise ProvisionError(
                f"pip download of mediapipe=={MEDIAPIPE_VERSION} failed: {last} (offline? "
                f"pass a wheel with --from-wheel PATH)")
        try:
            return _from_wheel(wheels[0]), f"downloaded {wheels[0].name}"
        except ProvisionError as exc:
            exc.usage = False
            raise


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except OSError as exc:
        raise ProvisionError(f"cannot write {path}: {exc.strerror or exc}") from None
