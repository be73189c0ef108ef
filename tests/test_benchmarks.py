"""Every benchmark runs to its end in its quick form (`run_all.py --quick`).

A benchmark that nothing runs breaks without anyone noticing: bench_serial stopped at its agent
phase for a whole stop once sensor names were checked. Nothing here judges a time; the targets
are judged by the benchmarks themselves, on a quiet machine.
"""

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import run_all  # noqa: E402 - the benchmarks folder is not a package


#: They time onnx-hands, so they need its provisioned models.
NEEDS_HAND_MODELS = {"bench_detectors.py", "bench_hands_recorder.py"}


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("script, argv", run_all.runs(quick=True),
                         ids=[script for script, _ in run_all.runs(quick=True)])
def test_the_benchmark_runs_to_its_end(script, argv, tmp_path):
    if script in NEEDS_HAND_MODELS:
        from edge_agent_plugins import onnx_hands

        if onnx_hands.unavailable_reason():
            pytest.skip(f"onnx-hands: {onnx_hands.unavailable_reason()}")
    proc = subprocess.run([sys.executable, str(BENCHMARKS / script), *argv], cwd=tmp_path,
                          capture_output=True, text=True, timeout=540)
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-3000:]
