"""A recording config for the tests that run `record`: the default source and marker
detector, marker-depth with a camera calibration beside the config, and the tables a test
adds (its store, source, devices or log level)."""

import json
from pathlib import Path

CAMERA = {"image_size": [320, 240], "K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]],
          "dist": [0, 0, 0, 0, 0]}


def record_config(folder: Path, tables: str = "", *, name: str = "agent.toml") -> Path:
    (folder / "cam.json").write_text(json.dumps(CAMERA))
    path = folder / name
    path.write_text('[estimator]\nplugin = "marker-depth"\ncalibration = "cam.json"\n' + tables)
    return path
