"""Opening within a deadline: a device that comes up late, or fails half way, is released."""

import threading
import time

import pytest

from edge_agent.deadline import OpenTimeout, open_within


def test_a_quick_open_returns_its_result_and_keeps_the_device():
    released = []
    assert open_within(lambda: 42, 1.0, release=lambda: released.append(1), name="t") == 42
    assert released == []


def test_an_open_that_raises_is_re_raised_and_released():
    released = []

    def fail():
        raise ValueError("half way")

    with pytest.raises(ValueError, match="half way"):
        open_within(fail, 1.0, release=lambda: released.append(1), name="t")
    assert released == [1]


def test_a_late_open_times_out_then_releases_what_it_opened():
    released = threading.Event()
    with pytest.raises(OpenTimeout, match="within 0.05 s"):
        open_within(lambda: time.sleep(0.3), 0.05, release=released.set, name="t")
    assert not released.is_set()
    assert released.wait(2.0)
