"""The session export document (DESIGN §8), built from the store; exporters write it out."""

from __future__ import annotations

import json
from typing import Any

from .store import Store


def session_export(store: Store, session_id: int) -> dict[str, Any]:
    s = store.session(session_id)
    trials = []
    for t in store.trials(session_id):
        status = t["status"] if t["status"] != "recording" else "incomplete"
        trials.append({
            "id": t["id"], "index": t["idx"], "status": status, "go_t_ns": t["go_t_ns"],
            "start_t_ns": t["start_t_ns"], "end_t_ns": t["end_t_ns"],
            "n_frames": t["n_frames"], "n_dropped": t["n_dropped"],
            "end_reason": t["end_reason"], "video_path": t["video_path"],
            "timestamps_path": t["timestamps_path"],
            "kinematics": json.loads(t["kinematics_json"]) if t["kinematics_json"] else None,
            "source_health": json.loads(t["source_health_json"]) if t["source_health_json"] else None,
            "events": store.events(t["id"]),
            "tracker_samples": store.tracker_samples(t["id"]),
            "metrics": store.metrics(t["id"]),
        })
    return {
        "session": {
            "id": s["id"], "subject": s["subject"], "started_utc": s["started_utc"],
            "anchor": {"t_ns": s["anchor_t_ns"], "utc_ns": s["anchor_utc_ns"]},
            "ended_t_ns": s["ended_t_ns"],
            "source_info": json.loads(s["source_info_json"]) if s["source_info_json"] else None,
            "plugins": store.session_plugins(session_id),
            "config": json.loads(s["config_json"]) if s["config_json"] else {},
        },
        "trials": trials,
    }
