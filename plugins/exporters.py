"""Session exporters: `json` (the DESIGN §8 document) and `csv` (one file per table)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from edge_agent.hookspecs import hookimpl


class JsonExporter:
    def export(self, session_export: dict[str, Any], out: Path) -> None:
        out.write_text(json.dumps(session_export, indent=2) + "\n", encoding="utf-8")


class CsvExporter:
    """A folder with trials.csv, events.csv, tracker_samples.csv and metrics.csv, for
    spreadsheets and R; `trial_id` joins them."""

    def export(self, session_export: dict[str, Any], out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        trials = session_export["trials"]
        scalar = ["id", "index", "status", "go_t_ns", "start_t_ns", "end_t_ns", "n_frames",
                  "n_dropped", "end_reason", "video_path", "timestamps_path"]
        _write(out / "trials.csv", scalar, [{k: t[k] for k in scalar} for t in trials])
        _write(out / "events.csv", ["trial_id", "kind", "t_ns", "seq", "device_t_us"],
               [{"trial_id": t["id"], **e} for t in trials for e in t["events"]])
        cols = ["trial_id", "sensor", "t_ns", "frame", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"]
        _write(out / "tracker_samples.csv", cols,
               [{"trial_id": t["id"], **s} for t in trials for s in t["tracker_samples"]])
        _write(out / "metrics.csv", ["trial_id", "name", "value"],
               [{"trial_id": t["id"], "name": k, "value": v}
                for t in trials for k, v in t["metrics"].items()])


def _write(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


@hookimpl
def register_exporters(register):
    register("json", lambda options, ctx: JsonExporter(), summary="session export JSON (DESIGN §8)")
    register("csv", lambda options, ctx: CsvExporter(), summary="a folder of CSV tables")
