"""`edge-agent demo`: one full session on the embedded default, checked against ground truth.

Everything a clinic session has, emulated by `hil_mocks`: the synthetic scene renders the
marker glove performing the trials (the camera); an emulated trigger box on a pseudo-terminal
gives the GO cues — on a schedule shared with the scene, so the virtual patient reacts to
them — and TTL sync pulses from its own drifting, wrapping µs counter; an emulated NDI Aurora
on another pseudo-terminal measures the same three points as the camera, in its own frame
(the table), at 40 Hz. The agent talks to both through its real serial plugins. The demo
writes the database, every trial's video, and a report comparing the stored metrics with the
truth and the camera with the EM reference, on the one host clock.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import compare
from . import config as config_mod
from .export import session_export
from .plugins import PluginHost
from .recorder import Recorder
from .store import Store
from .types import CLINICAL_POINTS

DEMO_PERIOD_S = 8.0
DEMO_FIRST_GO_S = 1.5
#: From the demo's set-up to its scene's start: the agent opens its devices and plugins meanwhile.
DEMO_LEAD_S = 2.5
#: How long after the last trial's time the demo waits before it ends the session anyway.
DEMO_GRACE_S = 30.0
DEMO_FPS = 60
DEMO_SIZE = (640, 480)
EM_SENSORS = {"0A": "thumb_tip", "0B": "index_tip", "0C": "wrist"}
TRUTH_METRICS = ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "peak_aperture_mm")


def run_demo(workdir: Path, host: PluginHost, *, trials: int = 5,
             detector: str = "color-markers") -> dict[str, Any]:
    from hil_mocks import photo_clip
    from hil_mocks.aurora import Aurora
    from hil_mocks.synthetic_scene import Scenario
    from hil_mocks.trigger_box import TriggerBox

    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    if detector not in host.providers["detector"]:
        raise config_mod.ConfigError(f"demo: unknown detector {detector!r} "
                                     f"(available: {', '.join(host.names('detector'))})")
    provides = host.get("detector", detector).provides
    if "markers" not in provides and "landmarks21" not in provides:
        raise config_mod.ConfigError(
            f"demo: detector {detector!r} gives neither markers nor hand landmarks")
    db = workdir / config_mod.DEFAULT_STORE
    clip = None
    if "markers" not in provides:  # built first: on a slow box it takes seconds
        clip = photo_clip.build_clip(workdir / "hand-clip.avi", period_s=DEMO_PERIOD_S,
                                     first_go_s=DEMO_FIRST_GO_S, fps=DEMO_FPS, size=DEMO_SIZE)
    # The first GO comes DEMO_LEAD_S + DEMO_FIRST_GO_S from now: the agent must be listening
    # by then (a GO sent before the port is open is lost).
    start_ns = time.monotonic_ns() + int(DEMO_LEAD_S * 1e9)
    scenario = Scenario(n_trials=trials, period_s=DEMO_PERIOD_S, first_go_s=DEMO_FIRST_GO_S, seed=0)
    go_ns = [start_ns + int(round(g * 1e9)) for g in scenario.go_times_s]
    calibration = workdir / "demo-camera.json"
    raw: dict[str, Any] = {
        "store": {"path": str(db)},
        "detector": {"plugin": detector},
        "session": {"subject": "DEMO", "trials": trials, "trial_duration_s": 6.0,
                    "pre_roll_s": 1.0},
    }
    box = TriggerBox(go_schedule_ns=go_ns, drift_ppm=35.0, jitter_us=50.0, ttl_interval_s=1.0)
    raw["trigger"] = [{"plugin": "serial-trigger", "port": box.port}]
    aurora = None
    if "markers" in provides:
        calibration.write_text(json.dumps(scenario.camera_calibration(*DEMO_SIZE), indent=2))
        raw["source"] = {"plugin": "synthetic", "fps": DEMO_FPS, "width": DEMO_SIZE[0],
                         "height": DEMO_SIZE[1], "trials": trials, "period_s": DEMO_PERIOD_S,
                         "first_go_s": DEMO_FIRST_GO_S, "seed": 0, "start_ns": start_ns}
        raw["estimator"] = {"plugin": "marker-depth", "calibration": str(calibration)}
        aurora = Aurora(tools=tuple(EM_SENSORS), rate_hz=40.0, drift_ppm=-20.0)
        aurora.pose_fn = _em_pose(scenario, aurora, start_ns)
        raw["tracker"] = [{"plugin": "ndi-aurora", "port": aurora.port, "sensors": EM_SENSORS}]
    else:
        calibration.write_text(json.dumps(photo_clip.camera_calibration(*DEMO_SIZE), indent=2))
        raw["source"] = {"plugin": "file", "path": str(clip), "loop": True, "realtime": True,
                         "start_ns": start_ns}
        estimator = "hand-pnp" if "world_landmarks" in provides else "finger-pnp"
        raw["estimator"] = {"plugin": estimator, "calibration": str(calibration)}
    cfg = config_mod.parse(raw, host, base_dir=workdir)
    with box, (aurora or contextlib.nullcontext()):
        recorder = Recorder(cfg, host, workdir=workdir)
        # A GO lost all the same (sent before the agent listened) leaves the session waiting
        # for a trial that never comes: end it after the last one's time instead of hanging.
        deadline_s = (go_ns[-1] - time.monotonic_ns()) / 1e9 + DEMO_PERIOD_S + DEMO_GRACE_S
        watchdog = threading.Timer(deadline_s, recorder.request_stop)
        watchdog.start()
        try:
            results = recorder.run()
        finally:
            watchdog.cancel()
    if "markers" not in provides:
        scenario = None  # a moved photo has no metric ground truth
    truth = [{k: scenario.truth_metrics(i).get(k) for k in TRUTH_METRICS} if scenario else {}
             for i in range(trials)]
    report_dir = workdir / "report"
    report_dir.mkdir(exist_ok=True)
    with Store(db) as store:
        doc = session_export(store, recorder.session.id)
        versus_em = [camera_vs_em(store, r.id, cfg.kinematics) for r in results]
    go_error_ms = [(t["go_t_ns"] - true) / 1e6 for t, true in zip(doc["trials"], go_ns)]
    (report_dir / f"session-{recorder.session.id}.json").write_text(json.dumps(doc, indent=2))
    summary = {
        "session": recorder.session.id, "db": str(db), "report_dir": str(report_dir),
        "results": results, "truth": truth,
        "trials": [{"index": r.index, "status": r.status, "n_frames": r.n_frames,
                    "n_dropped": r.n_dropped,
                    "metrics": {k: r.metrics.get(k) for k in TRUTH_METRICS},
                    "truth": truth[i], "go_error_ms": go_error_ms[i],
                    "camera_vs_em": versus_em[i]} for i, r in enumerate(results)],
    }
    (report_dir / "summary.json").write_text(json.dumps(
        {k: v for k, v in summary.items() if k != "results"}, indent=2))
    return summary


def camera_vs_em(store: Store, trial_id: int, params: Any) -> dict[str, Any]:
    """Agreement of the trial's camera aperture and wrist speed with the EM reference, both
    on the host clock (offset 0: one clock is the point)."""
    cam_rows = store.points3d(trial_id)
    em_rows = store.tracker_samples(trial_id)
    if not cam_rows or not em_rows:
        return {}
    t_ns = sorted({r["t_ns"] for r in cam_rows})
    index = {t: i for i, t in enumerate(t_ns)}
    cam = {n: np.full((len(t_ns), 3), np.nan) for n in CLINICAL_POINTS}
    for r in cam_rows:
        if r["name"] in cam:
            cam[r["name"]][index[r["t_ns"]]] = (r["x_mm"], r["y_mm"], r["z_mm"])
    t_s = np.array(t_ns) / 1e9
    em = compare.group_by_sensor((r["sensor"], r["t_ns"] / 1e9, (r["x_mm"], r["y_mm"], r["z_mm"]))
                                 for r in em_rows)
    try:
        result = compare.compare(
            compare.camera_series(t_s, cam["thumb_tip"], cam["index_tip"], cam["wrist"], params),
            compare.em_series(em, params), offset_s=0.0)
    except compare.CompareInputError:  # nothing to compare in this trial (no overlap)
        return {}
    return {k: result[k] for k in ("aperture_mm", "wrist_speed_mm_s")}


def _em_pose(scenario: Any, aurora: Any, start_ns: int):
    """The Aurora's view of the scene: each sensor at its ball, in the table frame."""
    R, t = scenario.T_table_cam[:3, :3], scenario.T_table_cam[:3, 3]

    def pose(device_s: float, handle: str) -> tuple[float, ...]:
        frame = int(round(device_s * aurora.rate_hz))
        scene_s = (aurora.frame_time_ns(frame) - start_ns) / 1e9
        p_cam = scenario.truth_points_mm(scene_s)[EM_SENSORS[handle]]
        x, y, z = R @ p_cam + t
        return (float(x), float(y), float(z), 1.0, 0.0, 0.0, 0.0)

    return pose
