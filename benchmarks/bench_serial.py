"""Serial devices against their emulators at a 1 kHz line rate: timing error and throughput.

Two phases of `--seconds` each (default 60), the same load in both, so the second can be
read as a ratio of the first:

* baseline: a bare pyserial loop per port, as one would write it without this project:
  `readline()` on the trigger box, stamping each line with the time `readline` returned, and
  `read(in_waiting or 1)` on the Liberty, counting bytes;
* agent: the `serial-trigger` and `polhemus-liberty` plugins on the same emulators.

The emulators (trigger box: T lines at 1 kHz, a drifting counter that wraps during the run,
firmware jitter; Liberty: 1 kHz frames × 3 stations) run in a child process, so the
measured process holds only the agent side, as on a clinic box. Printed: trigger-event
timestamp error percentiles against the box's true times, lost lines (must be zero: the exit
status is 1 otherwise), tracker samples per second; each with its ratio to the baseline.
A short Aurora phase (its real 40 Hz rate, polled over a paced 115200-baud line) and the cost
of the clock fit (against a full Theil–Sen refit with scipy on the same pairs) follow.

    python benchmarks/bench_serial.py
    python benchmarks/bench_serial.py --seconds 10
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path

from edge_agent.clock import ClockFit
from edge_agent.plugins import default_host
from edge_agent.types import PluginContext
from edge_agent_plugins.polhemus_liberty import BODY, HEADER

RATE_HZ = 1000.0
STATIONS = (1, 2, 3)
#: keypoint names for the stations, as a clinic's config would give them
SENSOR_NAMES = ("thumb_tip", "index_tip", "wrist")
RECORD_BYTES = HEADER + BODY.size


def _emulator_child(conn, kind: str, port: str, options: dict) -> None:
    if kind == "trigger":
        from hil_mocks.trigger_box import TriggerBox as Emu
    elif kind == "liberty":
        from hil_mocks.liberty import Liberty as Emu
    else:
        from hil_mocks.aurora import Aurora as Emu
    with Emu(port, **options) as emu:
        conn.send("ready")
        conn.recv()  # stop
        if kind == "aurora":
            served = [(s.frame, emu.frame_time_ns(s.frame)) for s in emu.served]
            conn.send(served)
        elif kind == "liberty":
            conn.send([(f.frame, f.t_ns, dict(f.outcome)) for f in emu.sent])
        else:
            conn.send([(t.kind, t.seq, t.event_ns, t.sent_ns, t.delivered) for t in emu.truth])


class Emulator:
    """An emulator in a child process, reachable at `port`; `stop()` returns its truth."""

    def __init__(self, kind: str, port: Path, **options) -> None:
        self.conn, child = mp.Pipe()
        self.proc = mp.get_context("fork").Process(
            target=_emulator_child, args=(child, kind, str(port), options), daemon=True)
        self.proc.start()
        if not self.conn.poll(10) or self.conn.recv() != "ready":
            sys.exit(f"bench_serial: the {kind} emulator did not start")
        self.port = str(port)

    def stop(self):
        self.conn.send("stop")
        truth = self.conn.recv()
        self.proc.join(5)
        return truth


def _ctx(events=None, samples=None) -> PluginContext:
    return PluginContext(config_dir=Path("."), data_dir=Path("."),
                         emit_event=(events.append if events is not None else None),
                         emit_sample=(samples.append if samples is not None else None))


@functools.cache
def _host():
    return default_host()


def _device(kind: str, name: str, options: dict, ctx: PluginContext):
    """A plugin device as the agent builds it: the plugin's defaults plus `options`."""
    return _host().get(kind, name).create(options, ctx)


def _percentiles(values: list[float]) -> dict[str, float]:
    v = sorted(values)
    if not v:
        return {k: float("nan") for k in ("p50", "p90", "p99", "max")}
    pick = lambda q: v[min(len(v) - 1, int(q * len(v)))]  # noqa: E731
    return {"p50": pick(0.5), "p90": pick(0.9), "p99": pick(0.99), "max": v[-1]}


def _trigger_truth(truth, since_ns: int, until_ns: int):
    t_lines = {seq: (event, sent) for kind, seq, event, sent, ok in truth if kind == "T" and ok}
    # Lines written before the reader had the port open are flushed by the open, and those
    # written just before it stopped may still be in flight: neither is counted as lost.
    expected = {s for s, (_, sent) in t_lines.items()
                if sent is not None and since_ns < sent < until_ns}
    return t_lines, expected


def phase(seconds: float, agent: bool, workdir: Path) -> dict:
    box = Emulator("trigger", workdir / "trigger", ttl_interval_s=1 / RATE_HZ, drift_ppm=55.0,
                   jitter_us=200.0, start_us=(1 << 32) - int(seconds / 3 * 1e6))
    lib = Emulator("liberty", workdir / "liberty", rate_hz=RATE_HZ, stations=STATIONS,
                   drift_ppm=-40.0)
    events: list = []
    samples: list = []
    stop = threading.Event()
    if agent:
        trig = _device("trigger", "serial-trigger",
                       {"port": box.port, "reconnect_max_s": 1.0}, _ctx(events))
        track = _device("tracker", "polhemus-liberty",
                        {"port": lib.port, "reconnect_max_s": 1.0, "frame_rate_hz": RATE_HZ,
                         "sensors": dict(zip(map(str, STATIONS), SENSOR_NAMES, strict=True))},
                        _ctx(samples=samples))
        trig.start()
        track.start()
        since = time.monotonic_ns()
        time.sleep(seconds)
        until = time.monotonic_ns() - 100_000_000
        trig.close()
        track.close()
        received = {e.seq: e.t_ns for e in events if e.kind == "ttl"}
        n_samples = len(samples)
        stats = {"trigger": trig.stats, "liberty": track.stats,
                 "drift_ppm": trig.clock.fit.drift_ppm}
    else:
        import serial

        lines: list[tuple[bytes, int]] = []
        n_bytes = [0]

        def trigger_loop() -> None:
            ser = serial.Serial(box.port, 115200, timeout=0.05)
            while not stop.is_set():
                line = ser.readline()
                if line.endswith(b"\n"):
                    lines.append((line, time.monotonic_ns()))
            ser.close()

        def liberty_loop() -> None:
            ser = serial.Serial(lib.port, 115200, timeout=0.05)
            for command in (b"F1\r", b"U1\r", b"O*,9,11,2,7\r", b"C\r"):
                ser.write(command)
            while not stop.is_set():
                n_bytes[0] += len(ser.read(ser.in_waiting or 1))
            ser.write(b"P")
            ser.close()

        threads = [threading.Thread(target=f) for f in (trigger_loop, liberty_loop)]
        for t in threads:
            t.start()
        time.sleep(0.2)  # the threads have opened their ports
        since = time.monotonic_ns()
        time.sleep(seconds)
        until = time.monotonic_ns() - 100_000_000
        stop.set()
        for t in threads:
            t.join()
        received = {}
        for line, t in lines:
            parts = line.strip().split(b",")
            if parts[0] == b"T" and len(parts) == 3:
                received[int(parts[1])] = t
        n_samples = n_bytes[0] // RECORD_BYTES
        stats = {}
    truth = box.stop()
    lib_truth = lib.stop()
    t_lines, expected = _trigger_truth(truth, since, until)
    errors_us = [abs(t - t_lines[s][0]) / 1e3 for s, t in received.items() if s in t_lines]
    sent_records = sum(1 for _, _, outcome in lib_truth for o in outcome.values() if o == "ok")
    return {"errors_us": _percentiles(errors_us), "lost": len(expected - set(received)),
            "lines": len(received), "samples_per_s": n_samples / seconds,
            "emulated_per_s": sent_records / seconds, "stats": stats}


def aurora_phase(seconds: float, workdir: Path) -> dict:
    emu = Emulator("aurora", workdir / "aurora", drift_ppm=30.0)
    samples: list = []
    dev = _device("tracker", "ndi-aurora", {"port": emu.port, "reconnect_max_s": 1.0},
                  _ctx(samples=samples))
    dev.start()
    time.sleep(seconds)
    dev.close()
    served = dict(emu.stop())
    frames = sorted({s.frame for s in samples})
    span = frames[-1] - frames[0] + 1 if frames else 0
    settled = [abs(s.t_ns - served[s.frame]) / 1e6 for s in samples
               if s.frame in served and s.frame > frames[0] + 40]
    return {"coverage": len(frames) / span if span else 0.0, "frames": len(frames),
            "errors_ms": _percentiles(settled), "polls": dev.stats.get("replies", 0)}


def clock_cost(seconds: int = 30, rate_hz: int = 1000) -> dict:
    """Per-pair and per-refit cost of ClockFit on `seconds` of a 1 kHz clock, against one full
    Theil–Sen fit (scipy) over the last second of the same pairs: what a naive refit-every-
    second would cost even if it looked at a single second."""
    import random

    from scipy.stats import theilslopes

    rng = random.Random(0)
    n = seconds * rate_hz
    dev = [i * 1e6 / rate_hz for i in range(n)]
    host = [int(d * 1000 * (1 - 50e-6) + rng.expovariate(1 / 100_000)) for d in dev]
    fit = ClockFit(1000.0)
    t0 = time.perf_counter()
    for d, h in zip(dev, host):
        fit.add(d, h)
    add_us = (time.perf_counter() - t0) / n * 1e6
    rounds = 200
    t0 = time.perf_counter()
    for _ in range(rounds):
        fit.refit()
    refit_us = (time.perf_counter() - t0) / rounds * 1e6
    t0 = time.perf_counter()
    theilslopes(host[-rate_hz:], dev[-rate_hz:])
    full_us = (time.perf_counter() - t0) * 1e6
    return {"pairs": n, "add_us": add_us, "refit_us": refit_us, "full_theil_sen_us": full_us,
            "full_pairs": rate_hz, "drift_ppm": fit.drift_ppm}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each phase")
    args = parser.parse_args()
    if args.seconds < 6:
        parser.error("--seconds must be at least 6 (the clock fit needs a few seconds)")
    with tempfile.TemporaryDirectory(prefix="bench-serial-") as tmp:
        work = Path(tmp)
        print(f"trigger box: T lines at {RATE_HZ:.0f} Hz; Liberty: {RATE_HZ:.0f} Hz x "
              f"{len(STATIONS)} stations; {args.seconds:.0f} s per phase", flush=True)
        base = phase(args.seconds, agent=False, workdir=work)
        agent = phase(args.seconds, agent=True, workdir=work)
        aurora = aurora_phase(min(args.seconds, 15.0), work)
    cost = clock_cost()

    print("\ntrigger-event timestamp error vs the box's true time (µs)")
    print(f"  {'':10} {'baseline':>10} {'agent':>10} {'ratio':>8}")
    for k in ("p50", "p90", "p99", "max"):
        b, a = base["errors_us"][k], agent["errors_us"][k]
        print(f"  {k:10} {b:10.1f} {a:10.1f} {a / b:8.3f}")
    print(f"  {'lines':10} {base['lines']:10d} {agent['lines']:10d} "
          f"{agent['lines'] / max(1, base['lines']):8.3f}")
    print(f"  {'lost':10} {base['lost']:10d} {agent['lost']:10d}")
    print(f"  fitted drift {agent['stats']['drift_ppm']:.2f} ppm (true 55)")
    print("\nLiberty throughput (records or samples per second)")
    print(f"  emulated {agent['emulated_per_s']:.0f}/s; baseline bare read "
          f"{base['samples_per_s']:.0f}/s; agent {agent['samples_per_s']:.0f}/s; "
          f"ratio agent/baseline {agent['samples_per_s'] / max(1.0, base['samples_per_s']):.3f}")
    faults = {k: v for k, v in agent["stats"]["liberty"].items() if k not in ("frames", "samples")}
    print(f"  parser faults: {faults or 'none'}")
    print(f"\nAurora at 40 Hz over a paced 115200 line: {aurora['frames']} frames, coverage "
          f"{aurora['coverage']:.3f}, {aurora['polls']} polls; frame time error (ms) "
          + ", ".join(f"{k} {v:.2f}" for k, v in aurora["errors_ms"].items()))
    print(f"\nclock fit over {cost['pairs']} pairs (1 kHz, 30 s): add {cost['add_us']:.2f} µs/pair, "
          f"refit {cost['refit_us']:.0f} µs; one scipy Theil-Sen over just {cost['full_pairs']} "
          f"of them {cost['full_theil_sen_us']:.0f} µs "
          f"(ratio refit/scipy {cost['refit_us'] / cost['full_theil_sen_us']:.4f}); "
          f"drift {cost['drift_ppm']:.2f} ppm (true +50)")
    if agent["lost"]:
        print(f"\nFAIL: the agent lost {agent['lost']} lines", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
