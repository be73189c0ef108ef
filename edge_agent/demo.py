"""`edge-agent demo`: one full session on the embedded default, checked against ground truth.

The synthetic scene (hil_mocks) renders the marker glove performing the trials; the GO cue
schedule is shared with the scene so the virtual patient reacts to it. The demo writes the
database, every trial's video, and a report comparing the stored metrics with the truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from . import config as config_mod
from .export import session_export
from .plugins import PluginHost
from .recorder import Recorder
from .store import Store

DEMO_PERIOD_S = 8.0
DEMO_FIRST_GO_S = 1.5
DEMO_FPS = 60
DEMO_SIZE = (640, 480)
TRUTH_METRICS = ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "peak_aperture_mm")


def run_demo(workdir: Path, host: PluginHost, *, trials: int = 5,
             detector: str = "color-markers") -> dict[str, Any]:
    from hil_mocks.synthetic_scene import Scenario

    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    scenario = Scenario(n_trials=trials, period_s=DEMO_PERIOD_S, first_go_s=DEMO_FIRST_GO_S, seed=0)
    calibration = workdir / "synthetic-camera.json"
    calibration.write_text(json.dumps(scenario.camera_calibration(*DEMO_SIZE), indent=2))
    db = workdir / "edge-agent.db"
    start_ns = time.monotonic_ns() + int(1.0e9)
    raw = {
        "store": {"path": str(db)},
        "source": {"plugin": "synthetic", "fps": DEMO_FPS, "width": DEMO_SIZE[0],
                   "height": DEMO_SIZE[1], "trials": trials, "period_s": DEMO_PERIOD_S,
                   "first_go_s": DEMO_FIRST_GO_S, "seed": 0, "start_ns": start_ns},
        "detector": {"plugin": detector},
        "estimator": {"plugin": "marker-depth", "calibration": str(calibration)},
        "session": {"subject": "DEMO", "trials": trials, "trial_duration_s": 6.0,
                    "pre_roll_s": 1.0},
    }
    cfg = config_mod.parse(raw, host, base_dir=workdir)
    go_ns = [start_ns + int(round(g * 1e9)) for g in scenario.go_times_s]
    recorder = Recorder(cfg, host, workdir=workdir, go_schedule_ns=go_ns)
    results = recorder.run()
    truth = [{k: scenario.truth_metrics(i).get(k) for k in TRUTH_METRICS} for i in range(trials)]
    report_dir = workdir / "report"
    report_dir.mkdir(exist_ok=True)
    with Store(db) as store:
        doc = session_export(store, recorder.session.id)
    (report_dir / f"session-{recorder.session.id}.json").write_text(json.dumps(doc, indent=2))
    summary = {
        "session": recorder.session.id, "db": str(db), "report_dir": str(report_dir),
        "results": results, "truth": truth,
        "trials": [{"index": r.index, "status": r.status, "n_frames": r.n_frames,
                    "n_dropped": r.n_dropped,
                    "metrics": {k: r.metrics.get(k) for k in TRUTH_METRICS},
                    "truth": truth[i]} for i, r in enumerate(results)],
    }
    (report_dir / "summary.json").write_text(json.dumps(
        {k: v for k, v in summary.items() if k != "results"}, indent=2))
    return summary
