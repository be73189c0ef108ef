"""Every benchmark, one after the other: `python benchmarks/run_all.py [--quick]`.

Each benchmark prints its own ratios against a baseline measured in the same run; this only
runs them in sequence (they must not share the two cores with each other). `--quick` shortens
the long phases for a smoke run (tests/test_benchmarks.py runs each so); the issue targets are
judged on the full runs.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
FULL = [
    ["bench_pipeline.py", "--seconds", "60"],
    ["bench_markers.py"],
    ["bench_detectors.py"],
    ["bench_hands_recorder.py"],
    ["bench_sources.py", "--seconds", "60"],
    ["bench_serial.py", "--seconds", "60"],
    ["hand_estimators.py"],
]
QUICK = {"bench_pipeline.py": ["--seconds", "4"], "bench_sources.py": ["--seconds", "4"],
         "bench_serial.py": ["--seconds", "6"], "bench_detectors.py": ["--rounds", "1"],
         "bench_hands_recorder.py": ["--rounds", "1", "--seconds", "3"]}


def runs(quick: bool) -> list[tuple[str, list[str]]]:
    """(script, arguments) of every benchmark, in the order they run."""
    return [(script, QUICK.get(script, rest) if quick else rest) for script, *rest in FULL]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short real-time phases")
    args = ap.parse_args()
    failed = []
    for script, argv in runs(args.quick):
        print(f"\n===== {script} {' '.join(argv)}", flush=True)
        if subprocess.run([sys.executable, str(HERE / script), *argv]).returncode != 0:
            failed.append(script)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
