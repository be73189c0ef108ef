"""Shared by the serial-device tests: a context that collects what a device emits."""

from __future__ import annotations

import time
from pathlib import Path

from edge_agent.types import PluginContext


class Sink:
    """A PluginContext whose emit_* collect what the device reports."""

    def __init__(self) -> None:
        self.events, self.pairs, self.samples = [], [], []
        self.ctx = PluginContext(config_dir=Path("."), data_dir=Path("."),
                                 emit_event=self.events.append,
                                 emit_sample=self.samples.append,
                                 emit_clock_pair=self.pairs.append)

    def kinds(self, *kinds: str):
        return [e for e in list(self.events) if e.kind in kinds]


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()
