"""laser-spot detector on rendered dots over textured, unevenly lit backgrounds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from edge_agent.types import Frame, PluginContext
from edge_agent_plugins import laser_spot

H, W = 480, 640


def _detector(**options):
    opts = {k: o.default for k, o in laser_spot.OPTIONS.items()}
    opts.update(options)
    return laser_spot.LaserSpotDetector(opts, PluginContext(config_dir=Path("."),
                                                            data_dir=Path(".")))


def background(rng, ambient=1.0):
    """Grey-brown texture (smoothed noise at two scales, slight colour), lit from one side."""
    import cv2

    coarse = cv2.resize(rng.normal(0, 1, (12, 16)).astype(np.float32), (W, H),
                        interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 1.5)
    base = 110 + 25 * coarse + 20 * fine
    tint = np.stack([base * 0.9, base * 0.97, base * 1.05], axis=-1)  # warm grey (B, G, R)
    tint += rng.normal(0, 3, tint.shape)  # sensor noise
    yy, xx = np.mgrid[0:H, 0:W]
    light = ambient * (0.45 + 0.9 * xx / W + 0.2 * yy / H)
    return tint * light[..., None]


def add_spot(img, u, v, sigma=1.8, peak=170.0):
    yy, xx = np.mgrid[0:H, 0:W]
    g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
    out = img.copy()
    out[..., 2] += peak * g
    out[..., 1] += 0.25 * peak * g
    out[..., 0] += 0.2 * peak * g
    return out


def frame(img):
    return Frame(image=np.clip(img, 0, 255).astype(np.uint8), t_ns=1, seq=1)


def test_subpixel_centre_on_textured_unevenly_lit_background():
    rng = np.random.default_rng(0)
    det = _detector()
    errors = []
    for _ in range(25):
        u, v = rng.uniform(30, W - 30), rng.uniform(30, H - 30)
        kp = det.detect(frame(add_spot(background(rng), u, v))).get("laser_spot")
        assert kp is not None
        assert kp.confidence > 0.5
        errors.append(math.hypot(kp.u_px - u, kp.v_px - v))
    assert max(errors) < 0.2, errors
    assert float(np.mean(errors)) < 0.08


def test_saturated_spot_in_bright_ambient_light():
    rng = np.random.default_rng(1)
    det = _detector()
    for _ in range(10):
        u, v = rng.uniform(30, W - 30), rng.uniform(30, H - 30)
        img = add_spot(background(rng, ambient=1.25), u, v, sigma=3.0, peak=400.0)
        kp = det.detect(frame(img)).get("laser_spot")
        assert kp is not None
        assert math.hypot(kp.u_px - u, kp.v_px - v) < 0.3
        assert 2.0 < kp.radius_px < 8.0


def test_no_false_positive_without_a_dot():
    import cv2

    rng = np.random.default_rng(2)
    det = _detector()
    for k in range(15):
        img = background(rng, ambient=rng.uniform(0.5, 1.8))
        if k % 3 == 1:  # a specular white highlight
            cv2.circle(img, (int(rng.uniform(50, 590)), int(rng.uniform(50, 430))), 3,
                       (255, 255, 255), -1)
        if k % 3 == 2:  # a red object much larger than a dot
            x, y = int(rng.uniform(50, 500)), int(rng.uniform(50, 350))
            img[y:y + 80, x:x + 90] = (40, 40, 200)
        assert det.detect(frame(img)).points == {}, k


def test_green_laser_and_plugin_registration():
    from edge_agent.plugins import PluginHost

    host = PluginHost(strict=True)
    host.add(laser_spot, name="laser-spot")
    provider = host.get("detector", "laser-spot")
    assert provider.provides == frozenset({"laser_spot"})
    det = provider.create({"color": "green"}, PluginContext(config_dir=Path("."),
                                                            data_dir=Path(".")))
    img = background(np.random.default_rng(3))
    yy, xx = np.mgrid[0:H, 0:W]
    img[..., 1] += 160 * np.exp(-((xx - 200.3) ** 2 + (yy - 100.7) ** 2) / 8.0)
    kp = det.detect(frame(img)).get("laser_spot")
    assert kp is not None and math.hypot(kp.u_px - 200.3, kp.v_px - 100.7) < 0.15
    with pytest.raises(Exception, match="color must be"):
        provider.create({"color": "blue"}, PluginContext(config_dir=Path("."),
                                                         data_dir=Path(".")))
