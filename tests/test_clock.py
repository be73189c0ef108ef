"""Clock maths: counter unwrapping and the robust device→host fit (edge_agent.clock)."""

from __future__ import annotations

import random
import statistics

import pytest

from edge_agent.clock import ClockFit, Unwrapper

WRAP = 1 << 32
H0 = 5 * 10**13  # a plausible monotonic_ns a few hours after boot


def test_unwrap_crosses_the_wrap_and_survives_long_pauses():
    uw = Unwrapper(32, 1e6)
    start = WRAP - 1_500_000  # wraps 1.5 s in
    truth = [start + i * 100_000 for i in range(120)]
    got = [uw.unwrap(t % WRAP, H0 + i * 100_000_000) for i, t in enumerate(truth)]
    assert got == truth and got[-1] > WRAP
    # Three hours without a line spans more than two periods; the host clock says how many.
    pause_us = 3 * 3600 * 10**6
    later = truth[-1] + pause_us
    assert uw.unwrap(later % WRAP, H0 + 119 * 100_000_000 + pause_us * 1000) == later
    assert later > 3 * WRAP


def test_a_corrupted_value_does_not_shift_later_values():
    uw = Unwrapper(32, 1e6)
    base = WRAP - 1000
    assert uw.unwrap(base, H0) == base
    uw.unwrap(12345, H0 + 1_000_000)  # garbage that looks like a wrap
    # The next good value lands where the host clock predicts, not a period away.
    assert uw.unwrap((base + 2000) % WRAP, H0 + 2_000_000) == base + 2000


def test_unwrap_rejects_out_of_range():
    with pytest.raises(ValueError):
        Unwrapper(32).unwrap(WRAP, H0)


def _simulate(fit: ClockFit, *, seconds: float, rate_hz: float, drift_ppm: float,
              floor_ns: float, seed: int = 1, probes_every: int = 0,
              outliers: bool = True) -> list[float]:
    """Feed a drifting µs clock read with latency; return mapping errors (ns) per pair."""
    rng = random.Random(seed)
    errors = []
    n = int(seconds * rate_hz)
    for i in range(n):
        true_ns = H0 + int(i * 1e9 / rate_hz) + rng.randint(0, int(3e8 / rate_hz))
        dev = 1_000_000 + (true_ns - H0) * (1 + drift_ppm * 1e-6) / 1000
        latency = floor_ns + rng.expovariate(1 / 150_000)
        if outliers and rng.random() < 0.02:
            latency += 20e6  # a reader that was descheduled for 20 ms
        fit.add(dev, int(true_ns + latency))
        if outliers and i == n // 3:
            fit.add(dev + 3e6, int(true_ns + latency))  # a counter value 3 s off
        if probes_every and i % probes_every == 0:
            sent = true_ns + 1000
            dev_p = 1_000_000 + (sent + floor_ns - H0) * (1 + drift_ppm * 1e-6) / 1000
            fit.add_probe(dev_p, int(sent), int(sent + 2 * floor_ns + rng.uniform(0, 50_000)))
        errors.append(fit.to_host(dev) - true_ns)
    return errors


def test_fit_recovers_drift_and_ignores_latency_spikes():
    fit = ClockFit(1000.0)
    errors = _simulate(fit, seconds=30, rate_hz=200, drift_ppm=80, floor_ns=40_000)
    assert fit.ready
    assert abs(fit.drift_ppm - 80) < 2
    settled = [abs(e) for e in errors[len(errors) // 3:]]
    # Without probes the map sits on the latency floor: late by about floor_ns, never by spikes.
    assert statistics.median(settled) < 80_000
    assert max(settled) < 250_000


def test_probes_remove_the_floor_latency():
    plain, probed = ClockFit(1000.0), ClockFit(1000.0)
    e_plain = _simulate(plain, seconds=20, rate_hz=100, drift_ppm=-35, floor_ns=600_000)
    e_probed = _simulate(probed, seconds=20, rate_hz=100, drift_ppm=-35, floor_ns=600_000,
                         probes_every=50)
    tail = slice(len(e_plain) // 2, None)
    assert statistics.median(e_plain[tail]) > 500_000  # envelope = truth + floor
    assert abs(statistics.median(e_probed[tail])) < 100_000
    assert probed.correction_ns > 400_000
    assert abs(probed.drift_ppm + 35) < 3


def test_before_the_fit_is_ready_the_best_offset_is_used():
    fit = ClockFit(1000.0)
    with pytest.raises(RuntimeError):
        fit.to_host(0)
    fit.add(1000, H0 + 900_000)
    assert not fit.ready
    assert fit.to_host(1000) == H0 + 900_000
    fit.add(2000, H0 + 1_500_000)  # less latency than the first: the offset follows it
    assert fit.to_host(2000) == H0 + 1_500_000
    assert fit.to_host(1000) == H0 + 500_000


def test_window_follows_a_change_of_rate_and_bounds_memory():
    fit = ClockFit(1000.0, bin_s=1.0, window_s=20.0)
    dev = 0.0
    host = H0
    for i in range(6000):  # 60 s at 100 Hz; the device changes rate after 30 s
        ppm = 100 if i < 3000 else -50
        host += 10_000_000
        dev += 10_000 * (1 + ppm * 1e-6)
        fit.add(dev, host + 30_000)
    assert fit.summary()["bins"] <= 21
    assert abs(fit.drift_ppm + 50) < 1
    assert abs(fit.to_device(fit.to_host(dev)) - dev) < 1e-3


def test_frame_counter_units():
    # The same machinery on a 40 Hz frame counter: nominal 25 ms per unit.
    fit = ClockFit(1e9 / 40)
    for k in range(400):
        true = H0 + int(k * 25e6 / (1 + 20e-6))
        fit.add(k, true + random.Random(k).randint(0, 4_000_000))
    assert abs(fit.drift_ppm - 20) < 10
    assert abs(fit.to_host(399) - (H0 + 399 * 25e6 / (1 + 20e-6))) < 1_000_000
