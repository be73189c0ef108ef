"""`edge-agent models provision`: sha256 checks, idempotence, repair, clear errors.

Wheels are built in tmp_path from the provisioned originals (the real MediaPipe bytes), so the
tests need no network; they skip only when provisioning was never run on this machine.
"""

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from edge_agent import cli_models, models
from edge_agent.models import provision as prov


def make_wheel(path, members):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("mediapipe/__init__.py", "")
        for name, data in members.items():
            z.writestr(prov.WHEEL_PREFIX + prov.SOURCES[name][0], data)
    return path


def run(*args):
    # cli_models.cli is the core's command group, with the models commands registered on it
    return CliRunner().invoke(cli_models.cli, list(map(str, args)), catch_exceptions=False)


def test_provision_from_wheel_is_complete_then_idempotent_then_repairs(
        tflite_originals, tmp_path, monkeypatch):
    wheel = make_wheel(tmp_path / "mediapipe-0.10.21-py3-none-any.whl", tflite_originals)
    out = tmp_path / "models"
    first = prov.provision(directory=out, from_wheel=wheel)
    assert not first.up_to_date
    assert set(first.files) == set(models.CATALOG)
    manifest = json.loads((out / models.MANIFEST).read_text())
    assert manifest["converter_version"] == prov.CONVERTER_VERSION
    assert models.read_manifest(out) == manifest
    assert models.converter_version(out) == prov.CONVERTER_VERSION
    for name, digest in manifest["files"].items():
        assert prov.file_sha256(out / name) == digest

    stamp = (out / "hand_landmark_lite.onnx").stat().st_mtime_ns
    hashed, real_sha256 = [], prov.file_sha256
    monkeypatch.setattr(prov, "file_sha256", lambda path: hashed.append(path.name) or
                        real_sha256(path))
    assert prov.provision(directory=out, from_wheel=wheel).up_to_date
    assert sorted(hashed) == sorted(models.CATALOG)  # each file hashed once per call
    monkeypatch.undo()
    assert prov.provision(directory=out).up_to_date  # no wheel needed when all is intact
    assert (out / "hand_landmark_lite.onnx").stat().st_mtime_ns == stamp

    (out / "hand_landmark_lite.onnx").write_bytes(b"truncated")
    assert prov.check(out)["hand_landmark_lite.onnx"] == "modified"
    repaired = prov.provision(directory=out, from_wheel=wheel)
    assert not repaired.up_to_date
    assert prov.check(out) == {name: "ok" for name in models.CATALOG}
    assert repaired.files == first.files  # the conversion is deterministic


def test_a_tampered_model_is_refused_with_both_hashes(tflite_originals, tmp_path):
    bad = dict(tflite_originals)
    data = tflite_originals["hand_landmark_lite.tflite"]
    bad["hand_landmark_lite.tflite"] = data[:100] + bytes([data[100] ^ 1]) + data[101:]
    wheel = make_wheel(tmp_path / "tampered.whl", bad)
    with pytest.raises(prov.ProvisionError) as err:
        prov.provision(directory=tmp_path / "m", from_wheel=wheel)
    assert err.value.usage
    assert "hand_landmark_lite.tflite" in str(err.value)
    assert prov.SOURCES["hand_landmark_lite.tflite"][1] in str(err.value)
    assert not (tmp_path / "m" / models.MANIFEST).exists()


def test_cli_bad_wheels_exit_2_with_one_line(tmp_path):
    notzip = tmp_path / "mediapipe.whl"
    notzip.write_text("not a zip")
    result = run("models", "provision", "--from-wheel", notzip, "--data-dir", tmp_path / "m")
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"edge-agent: error: {notzip}: not a wheel (zip) file"]

    newer = make_wheel(tmp_path / "mediapipe-0.10.30.whl", {})
    result = run("models", "provision", "--from-wheel", newer, "--data-dir", tmp_path / "m")
    assert result.exit_code == 2
    assert "is not in this wheel" in result.output and "0.10.21" in result.output


def test_missing_models_tell_the_user_to_provision(tmp_path, monkeypatch):
    monkeypatch.setenv(models.DATA_DIR_ENV, str(tmp_path / "empty"))
    with pytest.raises(models.ModelMissing, match="run `edge-agent models provision`"):
        models.model_path("palm_detection_lite.onnx")
    with pytest.raises(models.ModelMissing, match=f"--data-dir {tmp_path / 'other'}"):
        models.model_path("palm_detection_lite.onnx", tmp_path / "other")
    listing = json.loads(run("models", "list", "--json").output)
    assert listing["data_dir"] == str(tmp_path / "empty")
    assert {m["name"]: m["state"] for m in listing["models"]} == {
        name: "missing" for name in models.CATALOG}



@pytest.mark.parametrize("files", [[1, 2], None, {"a.onnx": 3}])
def test_a_malformed_manifest_counts_as_none(tmp_path, monkeypatch, files):
    """`models list` crashed with AttributeError/TypeError on it."""
    monkeypatch.setenv(models.DATA_DIR_ENV, str(tmp_path))
    (tmp_path / models.MANIFEST).write_text(json.dumps({"converter_version": 6,
                                                        "files": files}))
    name = next(iter(models.CATALOG))
    (tmp_path / name).write_bytes(b"x")
    assert models.read_manifest(tmp_path) is None and models.out_of_date(tmp_path)
    listing = json.loads(run("models", "list", "--json").output)
    assert {m["name"]: m["state"] for m in listing["models"]}[name] == "unknown"

def fake_mediapipe(root, originals):
    """An installed-looking `mediapipe` package under `root` holding the model files."""
    for name, data in originals.items():
        path = root / "mediapipe" / "modules" / prov.SOURCES[name][0]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    (root / "mediapipe" / "__init__.py").write_text("")
    return root / "mediapipe"


def test_provision_takes_the_models_of_an_installed_mediapipe(tflite_originals, tmp_path,
                                                              monkeypatch):
    package = fake_mediapipe(tmp_path / "site", tflite_originals)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.delitem(sys.modules, "mediapipe", raising=False)
    monkeypatch.setattr(prov, "_from_download", lambda log: pytest.fail("must not download"))
    done = prov.provision(directory=tmp_path / "m")
    assert done.source == f"installed mediapipe at {package}"
    assert prov.check(tmp_path / "m") == {name: "ok" for name in models.CATALOG}

    # an installed mediapipe whose files are not the pinned bytes is passed over
    (package / "modules" / prov.SOURCES["palm_detection_lite.tflite"][0]).write_bytes(b"x")
    assert prov._from_installed() is None


def test_provision_downloads_the_wheel_alone_when_no_mediapipe_is_installed(
        tflite_originals, tmp_path, monkeypatch):
    commands = []

    def pip(cmd, **kwargs):  # what `pip download -d DIR` leaves behind
        commands.append(cmd)
        target = Path(cmd[cmd.index("-d") + 1])
        make_wheel(target / f"mediapipe-{prov.MEDIAPIPE_VERSION}-cp311-cp311-linux.whl",
                   tflite_originals)
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(prov, "_from_installed", lambda: None)
    monkeypatch.setattr(prov.subprocess, "run", pip)
    done = prov.provision(directory=tmp_path / "m")
    assert done.source.startswith(f"downloaded mediapipe-{prov.MEDIAPIPE_VERSION}")
    assert prov.check(tmp_path / "m") == {name: "ok" for name in models.CATALOG}
    (cmd,) = commands
    assert cmd[1:4] == ["-m", "pip", "download"]
    assert {"--no-deps", "--only-binary=:all:",
            f"mediapipe=={prov.MEDIAPIPE_VERSION}"} <= set(cmd)

    # offline: pip fails, and the message says what to do instead
    monkeypatch.setattr(prov.subprocess, "run", lambda cmd, **kw: subprocess.CompletedProcess(
        cmd, 1, "", "ERROR: Could not find a version that satisfies the requirement\n"))
    with pytest.raises(prov.ProvisionError, match="Could not find a version.*--from-wheel"):
        prov.provision(directory=tmp_path / "other")
    assert not (tmp_path / "other" / models.MANIFEST).exists()
