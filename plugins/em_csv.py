"""`em-csv`: an EM recording exported by other software, replayed as a tracker.

Older studies were recorded with other EM systems (the thesis in the seeds used a MotionMonitor
at 100 Hz) and exist only as CSV exports. This tracker reads such a file and emits its samples
as `TrackerSample`s on the host clock, so the recorder stores them with the trials and the
comparison code treats them like a live Aurora or Liberty.

Placing the file on the host clock: the first sample lands `offset_s` after `start()`, and
every later one keeps its distance from the first (`t_ns = start + offset_s + (t - t_first)`).
With `realtime = true` (the default) each sample is emitted at its host time, so a replay runs
alongside a live camera; with `realtime = false` everything is emitted at once (an import).
One `ClockPair(kind="anchor")` records where the file's time axis was put.

Column mapping (all options, with defaults; see docs/em-csv.md for worked examples):

* ``layout = "long"``: one row per sensor sample, like the agent's own EM CSV
  (``t_s,sensor,x_mm,y_mm,z_mm,qw,qx,qy,qz``):
  ``sensor_column = "sensor"``, ``position_columns = ["x_mm", "y_mm", "z_mm"]``,
  ``quaternion_columns = ["qw", "qx", "qy", "qz"]`` (w first; ``[]`` when the file has no
  orientation: the identity is used).
* ``layout = "wide"``: one row per time, columns per sensor:
  ``columns = { thumb_tip = ["Thumb X", "Thumb Y", "Thumb Z"], ... }``, three position
  columns or three plus four quaternion columns (w, x, y, z) per sensor.
* ``time_column = "t_s"`` and ``time_scale_s = 1.0`` (seconds per unit: 0.001 for ms); with
  ``time_column = ""`` rows are taken at ``sample_rate_hz``.
* ``length_scale_mm = 1.0``: mm per position unit (10 for cm, 25.4 for inches, 1000 for m).
* ``sensors = { "Sensor 1" = "thumb_tip" }`` renames sensor ids (long layout: values of the
  sensor column; wide layout: keys of ``columns``) to keypoint names.
* ``delimiter = ""`` (detect among comma, semicolon, tab), ``decimal = "."`` (``","`` for
  exports with decimal commas), ``skip_rows = 0`` (lines of preamble before the header).

A structural problem (missing file, missing column, bad option) is a PluginError when the
tracker is created, naming the file and the column. A bad row (unparseable time, time going backwards) is counted,
logged once and skipped; an empty position cell is a missing sample for that sensor only.
"""

from __future__ import annotations

import csv
import io
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import ClockPair, PluginContext, PluginError, TrackerSample

from .sensor_names import sensor_map
from .serial_common import FaultLog


@dataclass(slots=True)
class _Row:
    t_s: float
    sensor: str
    frame: int
    values: tuple[float, ...]  # x, y, z mm, qw, qx, qy, qz


class EmCsv:
    plugin_name = "em-csv"

    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.ctx = ctx
        self.path = ctx.resolve(options["path"])
        self.source = f"em-csv:{self.path}"
        self.options = options
        self.log = ctx.log.getChild(self.plugin_name)
        self._stats: Counter[str] = Counter()
        self.fault = FaultLog(self.source, self._stats, self.log)
        self._check_options()
        self._rename = sensor_map(options["sensors"], self.source)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # read when configured: a file that is missing or malformed is bad input (exit 2),
        # not a device failing to start
        self.rows: list[_Row] = self.load()

    @property
    def stats(self) -> dict[str, int]:
        return dict(self._stats)

    def _fail(self, message: str) -> PluginError:
        return PluginError(f"em-csv {self.path}: {message}")

    def _check_options(self) -> None:
        o = self.options
        if o["layout"] == "wide" and not o["columns"]:
            raise self._fail("layout \"wide\" needs columns = { sensor = [x, y, z, ...] }")
        for sensor, cols in o["columns"].items():
            if not isinstance(cols, list) or len(cols) not in (3, 7):
                raise self._fail(f"columns.{sensor} must list 3 position columns, or 3 plus "
                                 "4 quaternion columns (w, x, y, z)")
        if len(o["position_columns"]) != 3:
            raise self._fail("position_columns must name 3 columns")
        if len(o["quaternion_columns"]) not in (0, 4):
            raise self._fail("quaternion_columns must name 4 columns (w, x, y, z) or none")
        if not o["time_column"] and o["sample_rate_hz"] == 0:
            raise self._fail("without a time_column, sample_rate_hz must be positive")

    # -- reading -----------------------------------------------------------------------------

    def load(self) -> list[_Row]:
        """Parse the whole file (it is small: minutes at 100 Hz); raise PluginError on structure."""
        o = self.options
        try:
            text = self.path.read_text(encoding="utf-8-sig", errors="replace")
        except OSError as exc:
            raise self._fail(f"cannot read: {exc.strerror or exc}") from None
        lines = text.splitlines()[o["skip_rows"]:]
        if not lines:
            raise self._fail("no header line")
        delimiter = o["delimiter"] or _sniff(lines[0], o["decimal"])
        reader = csv.reader(io.StringIO("\n".join(lines)), delimiter=delimiter)
        header = [h.strip() for h in next(reader)]
        index = {name: i for i, name in enumerate(header)}

        def col(name: str) -> int:
            if name not in index:
                raise self._fail(f"no column {name!r} (line {o['skip_rows'] + 1} has: "
                                 f"{', '.join(header)})")
            return index[name]

        t_col = col(o["time_column"]) if o["time_column"] else None
        if o["layout"] == "long":
            s_col = col(o["sensor_column"])
            layout = [(None, [col(c) for c in o["position_columns"]],
                       [col(c) for c in o["quaternion_columns"]])]
        else:
            s_col = None
            layout = [(sensor, [col(c) for c in cols[:3]], [col(c) for c in cols[3:]])
                      for sensor, cols in o["columns"].items()]
        rows: list[_Row] = []
        # Time must not go back for a sensor; an export may list one sensor after another
        # (long layout), so each sensor keeps its own last time.
        last_t: dict[str | None, float] = {}
        try:
            for n, cells in enumerate(reader, start=1):
                self._row(rows, last_t, n, cells, t_col, s_col, layout)
        except csv.Error as exc:  # a stray quote swallows the rest of the file into one field
            raise self._fail(f"line {o['skip_rows'] + reader.line_num}: {exc}") from None
        if not rows:
            raise self._fail("no usable samples")
        rows.sort(key=lambda r: r.t_s)  # replayed in time order, whatever the file's order
        self._stats["rows"] = len(rows)
        return rows

    def _row(self, rows: list[_Row], last_t: dict[str | None, float], n: int, cells: list[str],
             t_col: int | None, s_col: int | None, layout: list) -> None:
        """One CSV row → its samples in `rows`; a bad row is counted as a fault and skipped."""
        o = self.options
        line_no = o["skip_rows"] + 1 + n
        if not any(c.strip() for c in cells):
            return
        if t_col is not None:
            t = self._number(cells, t_col)
            if t is None or not math.isfinite(t):
                self.fault("malformed_row", f"line {line_no}: time {_cell(cells, t_col)!r}")
                return
            t *= o["time_scale_s"]
        else:
            t = (n - 1) / o["sample_rate_hz"]
        sensor_of_row = None if s_col is None else _cell(cells, s_col).strip()
        if t < last_t.get(sensor_of_row, -math.inf):
            self.fault("time_backwards", f"line {line_no}")
            return
        last_t[sensor_of_row] = t
        for sensor, pos_cols, quat_cols in layout:
            name = sensor if s_col is None else sensor_of_row
            if not name:
                self.fault("malformed_row", f"line {line_no}: no sensor")
                continue
            pos = [self._number(cells, c) for c in pos_cols]
            if any(v is None for v in pos):
                self._stats["missing_values"] += 1
                continue
            quat = [self._number(cells, c) for c in quat_cols] if quat_cols else [1.0, 0, 0, 0]
            if any(v is None for v in quat):
                quat = [math.nan] * 4
            k = o["length_scale_mm"]
            rows.append(_Row(t, self._rename.get(name, name), n,
                             (pos[0] * k, pos[1] * k, pos[2] * k, *quat)))  # type: ignore[operator]

    def _number(self, cells: list[str], i: int) -> float | None:
        text = _cell(cells, i).strip()
        if not text:
            return None
        if self.options["decimal"] == ",":
            text = text.replace(",", ".")
        try:
            return float(text)
        except ValueError:
            self.fault("bad_number", text[:20])
            return None

    # -- device ------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        start_ns = time.monotonic_ns() + int(self.options["offset_s"] * 1e9)
        t_first = self.rows[0].t_s
        self.ctx.emit_clock_pair(ClockPair(self.source, t_first, start_ns, "anchor"))
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(start_ns, t_first),
                                        name=self.source, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    @property
    def finished(self) -> bool:
        """True once every sample of the file has been emitted."""
        return self._stats["emitted"] == len(self.rows) > 0

    def _run(self, start_ns: int, t_first: float) -> None:
        realtime = self.options["realtime"]
        for row in self.rows:
            t_ns = start_ns + round((row.t_s - t_first) * 1e9)
            if realtime:
                wait_s = (t_ns - time.monotonic_ns()) / 1e9
                if wait_s > 0 and self._stop.wait(wait_s):
                    return
            elif self._stop.is_set():
                return
            x, y, z, qw, qx, qy, qz = row.values
            self.ctx.emit_sample(TrackerSample(row.sensor, t_ns, row.frame, x, y, z,
                                               qw, qx, qy, qz))
            self._stats["emitted"] += 1


def _cell(cells: list[str], i: int) -> str:
    return cells[i] if i < len(cells) else ""


def _sniff(header: str, decimal: str) -> str:
    candidates = [d for d in (",", ";", "\t") if not (d == "," and decimal == ",")]
    return max(candidates, key=header.count) if any(header.count(d) for d in candidates) else ","


@hookimpl
def register_trackers(register):
    register(
        "em-csv", EmCsv,
        options={
            "path": Option(str, help="the CSV file (relative to the config file)"),
            "layout": Option(str, "long", '"long" (row per sensor sample) or "wide"',
                             choices=("long", "wide")),
            "time_column": Option(str, "t_s", 'time column; "" when rows are evenly spaced'),
            "time_scale_s": Option(float, 1.0, "seconds per unit of the time column", above=0),
            "sample_rate_hz": Option(float, 0.0, "row rate when there is no time column",
                                     at_least=0),
            "length_scale_mm": Option(float, 1.0, "mm per position unit (10: cm, 25.4: in)",
                                      above=0),
            "sensor_column": Option(str, "sensor", "long layout: the sensor id column"),
            "position_columns": Option(list, ["x_mm", "y_mm", "z_mm"],
                                       "long layout: x, y, z columns"),
            "quaternion_columns": Option(list, ["qw", "qx", "qy", "qz"],
                                         "long layout: w, x, y, z columns, or []"),
            "columns": Option(dict, {}, "wide layout: sensor → [x, y, z(, qw, qx, qy, qz)]"),
            "sensors": Option(dict, {}, "sensor id → keypoint name"),
            "delimiter": Option(str, "", 'field separator; "" detects , ; or tab'),
            "decimal": Option(str, ".", 'decimal mark, "." or ","', choices=(".", ",")),
            "skip_rows": Option(int, 0, "preamble lines before the header", at_least=0),
            "realtime": Option(bool, True, "emit each sample at its time (false: all at once)"),
            "offset_s": Option(float, 0.0, "where the first sample lands after start()"),
        },
        summary="EM recording imported from a CSV export (documented column mapping)",
    )
