"""em-csv: EM recordings exported by other software, replayed through the column mapping."""

from __future__ import annotations

import time

import pytest

from edge_agent.types import PluginError
from serial_sink import Sink, wait_for


def make(host, tmp_path, sink: Sink, text: str, **options):
    path = tmp_path / "em.csv"
    path.write_text(text, encoding="utf-8")
    sink.ctx.config_dir = tmp_path
    return host.get("tracker", "em-csv").create({"path": "em.csv", **options}, sink.ctx)


def test_long_layout_is_the_agents_own_em_csv(host, tmp_path):
    sink = Sink()
    text = ("t_s,sensor,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
            "10.00,wrist,1.5,2,3,1,0,0,0\n"
            "10.00,thumb_tip,4,5,6,0.7071,0.7071,0,0\n"
            "10.01,wrist,1.6,2,3,1,0,0,0\n")
    dev = make(host, tmp_path, sink, text, realtime=False)
    before = time.monotonic_ns()
    dev.start()
    assert wait_for(lambda: dev.finished, 2)
    dev.close()
    s = sink.samples
    assert [(x.sensor, x.x_mm, x.qw) for x in s] == [("wrist", 1.5, 1.0), ("thumb_tip", 4.0, 0.7071),
                                                     ("wrist", 1.6, 1.0)]
    assert s[0].t_ns == s[1].t_ns >= before
    assert abs((s[2].t_ns - s[0].t_ns) - 10_000_000) <= 1
    (anchor,) = sink.pairs
    assert anchor.kind == "anchor" and anchor.device_t == 10.0 and anchor.host_t_ns == s[0].t_ns


MOTION_MONITOR = """\
Exported by MotionMonitor
Subject;P001
Rate;100 Hz
Time [ms];Thumb X;Thumb Y;Thumb Z;Index X;Index Y;Index Z;Wrist X;Wrist Y;Wrist Z
0;1,5;2,0;3,0;4,0;5,0;6,0;7,0;8,0;9,0
10;1,6;2,0;3,0;;5,0;6,0;7,0;8,0;9,0
oops;1;1;1;1;1;1;1;1;1
5;1;1;1;1;1;1;1;1;1
20;1,7;2,0;3,0;4,2;5,0;6,0;7,0;8,0;9,5
"""


def test_wide_export_with_preamble_decimal_commas_cm_and_ms(host, tmp_path):
    sink = Sink()
    dev = make(host, tmp_path, sink, MOTION_MONITOR, layout="wide", skip_rows=3,
               time_column="Time [ms]", time_scale_s=0.001, length_scale_mm=10.0, decimal=",",
               columns={"Sensor 1": ["Thumb X", "Thumb Y", "Thumb Z"],
                        "Sensor 2": ["Index X", "Index Y", "Index Z"],
                        "Sensor 3": ["Wrist X", "Wrist Y", "Wrist Z"]},
               sensors={"Sensor 1": "thumb_tip", "Sensor 2": "index_tip", "Sensor 3": "wrist"},
               realtime=False)
    dev.start()
    assert wait_for(lambda: dev.finished, 2)
    dev.close()
    got = [(s.sensor, round(s.x_mm, 6), (s.t_ns - sink.samples[0].t_ns) // 1_000_000)
           for s in sink.samples]
    assert got == [("thumb_tip", 15.0, 0), ("index_tip", 40.0, 0), ("wrist", 70.0, 0),
                   ("thumb_tip", 16.0, 10), ("wrist", 70.0, 10),  # the empty Index X cell
                   ("thumb_tip", 17.0, 20), ("index_tip", 42.0, 20), ("wrist", 70.0, 20)]
    assert all((s.qw, s.qx) == (1.0, 0.0) for s in sink.samples)  # no orientation: identity
    stats = dev.stats
    assert stats["malformed_row"] == 1 and stats["time_backwards"] == 1
    assert stats["missing_values"] == 1 and stats["rows"] == 8


def test_realtime_replay_emits_each_sample_at_its_host_time(host, tmp_path):
    sink = Sink()
    emitted_at = []
    sink.ctx.emit_sample = lambda s: (emitted_at.append(time.monotonic_ns()),
                                      sink.samples.append(s))
    rows = "".join(f"{i * 0.05:.2f},wrist,{i},0,0\n" for i in range(8))
    dev = make(host, tmp_path, sink, "t_s,sensor,x_mm,y_mm,z_mm\n" + rows,
               quaternion_columns=[], offset_s=0.1)
    start = time.monotonic_ns()
    dev.start()
    assert wait_for(lambda: dev.finished, 2)
    dev.close()
    assert sink.samples[0].t_ns - start >= 100_000_000
    lags_ms = [(at - s.t_ns) / 1e6 for at, s in zip(emitted_at, sink.samples)]
    assert all(0 <= lag < 30 for lag in lags_ms), lags_ms


@pytest.mark.parametrize("options, message", [
    ({}, "no column 'sensor'"),
    ({"layout": "wide"}, "needs columns"),
    ({"layout": "diagonal"}, "layout must be"),
    ({"position_columns": ["x"]}, "3 columns"),
    ({"time_column": ""}, "sample_rate_hz must be positive"),
])
def test_structural_problems_are_clear_errors(host, tmp_path, options, message):
    with pytest.raises(PluginError, match=message):
        make(host, tmp_path, Sink(), "t_s,x_mm,y_mm,z_mm\n0,1,2,3\n", **options).start()


def test_missing_file_names_the_path(host, tmp_path):
    sink = Sink()
    sink.ctx.config_dir = tmp_path
    with pytest.raises(PluginError, match="gone.csv: cannot read"):
        host.get("tracker", "em-csv").create({"path": "gone.csv"}, sink.ctx)


def test_a_long_export_listing_one_sensor_after_another_is_replayed_whole(host, tmp_path):
    """The time check ran across sensors: two thirds of such a file were dropped as going back
    in time."""
    sink = Sink()
    rows = [f"{i / 100:.2f},{name},{i},0,0,1,0,0,0"
            for name in ("thumb_tip", "index_tip", "wrist") for i in range(50)]
    dev = make(host, tmp_path, sink, "t_s,sensor,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
               + "\n".join(rows) + "\n", realtime=False)
    dev.start()
    assert wait_for(lambda: dev.finished, 2)
    dev.close()
    assert "time_backwards" not in dev.stats and len(sink.samples) == 150
    assert [s.t_ns for s in sink.samples] == sorted(s.t_ns for s in sink.samples)


def test_a_stray_quote_is_a_clear_error_naming_the_line(host, tmp_path):
    rows = [f"{i / 100:.2f},wrist,1,2,3,1,0,0,0" for i in range(6000)]  # > the 128 kB field limit
    rows[5] = '0.05,wrist,"1.5,2,3,1,0,0,0'
    with pytest.raises(PluginError, match=r"em.csv: line \d+: field larger than field limit"):
        make(host, tmp_path, Sink(), "t_s,sensor,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
             + "\n".join(rows) + "\n")


def test_sensor_names_must_be_keypoints(host, tmp_path):
    with pytest.raises(PluginError, match=r"sensors 'Sensor 1' = 'thumbtip' is not a keypoint"):
        make(host, tmp_path, Sink(), "t_s,sensor,x_mm,y_mm,z_mm\n0,a,1,2,3\n",
             sensors={"Sensor 1": "thumbtip"})


def test_a_file_error_is_bad_config_for_record(tmp_path):
    """A missing column was found at start(), which every device start failure maps to
    exit 1 (a runtime failure the unit retries forever)."""
    import subprocess
    import sys

    from agent_config import record_config

    (tmp_path / "em.csv").write_text("time,sensor,x,y,z\n0,wrist,1,2,3\n")
    cfg = record_config(tmp_path, '[[tracker]]\nplugin = "em-csv"\npath = "em.csv"\n')
    res = subprocess.run([sys.executable, "-m", "edge_agent", "record", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert "no column 't_s'" in res.stderr and len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("option", ["time_scale_s", "length_scale_mm"])
def test_a_scale_that_is_not_a_finite_positive_number_is_refused(host, tmp_path, option):
    """nan passed the hand-written `<= 0` check: every time became nan and the replay died."""
    with pytest.raises(PluginError, match=f"{option} must be above 0, not nan"):
        make(host, tmp_path, Sink(), "t_s,sensor,x_mm,y_mm,z_mm\n0,wrist,1,2,3\n",
             **{option: float("nan")})
