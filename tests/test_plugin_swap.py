"""Detectors and estimators are swapped by config alone, including a detector from another
distribution that the core has never heard of (examples/third_party_detector)."""

from __future__ import annotations

import importlib.metadata
import itertools
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent import config
from edge_agent.config import ConfigError
from edge_agent.plugins import PluginHost
from edge_agent.types import Frame, PluginContext

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "third_party_detector"
EXAMPLE_DIST = "edge-agent-brightest-spot"
EXAMPLE_MODULE = "edge_agent_brightest_spot"


@pytest.fixture(scope="module")
def example_target(tmp_path_factory):
    """The example installed as pip would for a user, but into a private folder.

    `--target` plus `--no-deps` leaves the running environment as it was: the folder is put on
    sys.path only while a test runs, and importlib.metadata finds the entry point there.
    """
    src = tmp_path_factory.mktemp("src") / "third_party_detector"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    target = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
         str(src)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return target


@pytest.fixture
def host(example_target, monkeypatch):
    monkeypatch.syspath_prepend(str(example_target))
    h = PluginHost(strict=False)
    h.load_entrypoints()
    yield h
    sys.modules.pop(EXAMPLE_MODULE, None)


def test_the_third_party_detector_is_found_from_its_own_distribution(host):
    p = host.get("detector", "brightest-spot")
    assert p.origin == EXAMPLE_DIST and p.version == "0.1.0" and p.available
    assert not [f for f in host.failures if f.name == "brightest-spot"]


def test_the_environment_is_left_unchanged(example_target):
    # outside the `host` fixture the example is not importable or listed
    with pytest.raises(importlib.metadata.PackageNotFoundError):
        importlib.metadata.distribution(EXAMPLE_DIST)
    assert EXAMPLE_MODULE not in sys.modules


_SAMPLE = {str: "camera.json", int: 1, float: 1.0, bool: True, list: [], dict: {}}


def _required(host, kind, name):
    """Values for the options a provider requires, so only the pairing is being tested."""
    out = {}
    for key, opt in host.get(kind, name).options.items():
        if opt.required:
            t = opt.type[0] if isinstance(opt.type, tuple) else opt.type
            out[key] = _SAMPLE[t]
    return out


def _raw(detector, estimator, host=None):
    det = _required(host, "detector", detector) if host else {}
    est = _required(host, "estimator", estimator) if host else {}
    return {"detector": {"plugin": detector, **det}, "estimator": {"plugin": estimator, **est}}


def test_every_compatible_pair_parses_every_other_names_both(host):
    detectors, estimators = host.names("detector"), host.names("estimator")
    assert {"brightest-spot", "color-markers", "mediapipe-hands", "onnx-hands"} <= set(detectors)
    assert {"hand-pnp", "finger-pnp"} <= set(estimators)
    n_ok = 0
    for det, est in itertools.product(detectors, estimators):
        needs = host.get("estimator", est).requires
        gives = host.get("detector", det).provides
        if needs <= gives:
            cfg = config.parse(_raw(det, est, host), host)
            assert (cfg.detector.plugin, cfg.estimator.plugin) == (det, est)
            n_ok += 1
        else:
            with pytest.raises(ConfigError) as err:
                config.parse(_raw(det, est, host), host)
            assert repr(det) in str(err.value) and repr(est) in str(err.value)
    assert n_ok >= 3


def test_markers_cannot_feed_hand_pnp(host):
    with pytest.raises(ConfigError, match=r"estimator 'hand-pnp' needs landmarks21, "
                                          r"world_landmarks, which detector 'color-markers'"):
        config.parse(_raw("color-markers", "hand-pnp"), host)
    with pytest.raises(ConfigError, match=r"'finger-pnp'.*'brightest-spot'"):
        config.parse(_raw("brightest-spot", "finger-pnp"), host)



def test_a_third_party_option_out_of_its_bounds_is_a_config_error(host):
    with pytest.raises(ConfigError, match=r"\[detector\] threshold must be at least 0 and at "
                                          r"most 255, not 300"):
        config.parse({"detector": {"plugin": "brightest-spot", "threshold": 300},
                      "estimator": {"plugin": "stereo-depth"}}, host)

def test_third_party_detector_runs_with_a_builtin_estimator(host, tmp_path):
    cfg = config.parse({"detector": {"plugin": "brightest-spot", "name": "index_tip"},
                        "estimator": {"plugin": "stereo-depth"}}, host)
    ctx = PluginContext(config_dir=tmp_path, data_dir=tmp_path)
    detector = host.get("detector", cfg.detector.plugin).create(cfg.detector.options, ctx)
    estimator = host.get("estimator", cfg.estimator.plugin).create(cfg.estimator.options, ctx)

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    image = np.full((480, 640, 3), 40, np.uint8)
    cv2.circle(image, (400, 200), 5, (255, 255, 255), -1)
    depth = np.full((480, 640), 500, np.uint16)
    frame = Frame(image=image, t_ns=5, seq=1, depth_mm=depth, intrinsics=K)

    kp = detector.detect(frame)
    spot = kp.get("index_tip")
    assert spot is not None and abs(spot.u_px - 400) < 0.2 and abs(spot.v_px - 200) < 0.2
    assert 3.0 < spot.radius_px < 6.5  # the part above threshold of a 5 px disc
    p = estimator.estimate(kp, frame).points["index_tip"]
    assert p.z_mm == pytest.approx(500, abs=1)
    assert p.x_mm == pytest.approx((400 - 319.5) * 500 / 600, abs=0.5)
    assert p.y_mm == pytest.approx((200 - 239.5) * 500 / 600, abs=0.5)

    dark = Frame(image=np.full((480, 640, 3), 40, np.uint8), t_ns=6, seq=2, depth_mm=depth,
                 intrinsics=K)
    assert detector.detect(dark).points == {}
