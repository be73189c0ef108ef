"""Clock maths: counter unwrapping and the robust device→host fit (edge_agent.clock)."""

from __future__ import annotations

import random
import statistics

import pytest

from edge_agent.clock import MIN_PROBES, ClockFit, Unwrapper

WRAP = 1 << 32
H0 = 5 * 10**13  # a plausible monotonic_ns a few hours after boot


class _Counter:
    """A µs counter as a device's clock reads it: unwrapped against the fit's reference, then
    judged by the fit."""

    def __init__(self) -> None:
        self.fit = ClockFit(1000.0)
        self.unwrapper = Unwrapper(32, self.fit.continuity)

    def unwrap(self, raw: int, host_ns: int) -> int:
        value = self.unwrapper.unwrap(raw, host_ns)
        self.fit.add(value, host_ns)
        return value


def test_unwrap_crosses_the_wrap_and_survives_long_pauses():
    uw = _Counter()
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
    uw = _Counter()
    base = WRAP - 1000
    assert uw.unwrap(base, H0) == base
    uw.unwrap(12345, H0 + 1_000_000)  # garbage that looks like a wrap
    # The next good value lands where the host clock predicts, not a period away.
    assert uw.unwrap((base + 2000) % WRAP, H0 + 2_000_000) == base + 2000


def test_unwrap_rejects_out_of_range():
    with pytest.raises(ValueError):
        _Counter().unwrap(WRAP, H0)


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


def test_a_bit_31_flip_does_not_shift_later_values():
    uw = _Counter()
    assert uw.unwrap(1000, H0) == 1000
    uw.unwrap(2000 + (1 << 31), H0 + 1_000_000)  # half a period off: the wrap is a coin toss
    # Read 50 µs late, the next good value would be a period off if the flip were remembered.
    assert uw.unwrap(3000, H0 + 2_050_000) == 3000


def test_values_that_outvote_a_bad_reference_replace_it():
    uw = _Counter()
    uw.unwrap((1 << 31) + 1000, H0 + 1_025_000)  # a first value half a period off
    # Read alternately 25 µs earlier and later than it: each value, predicted from it, is
    # just under or just over half a period away, so its nearest wrap flips back and forth.
    got = [uw.unwrap(1000 + i * 100_000, H0 + 1_000_000 + i * 100_000_000 + 50_000 * (i % 2))
           for i in range(1, 30)]
    assert all(b - a == 100_000 for a, b in zip(got, got[1:]))


def _clean_pairs(seconds: float, rate_hz: float = 100, latency_ns: int = 50_000):
    """(device µs, read ns, true ns) of an ideal µs counter read with a constant latency."""
    for i in range(int(seconds * rate_hz)):
        true_ns = H0 + i * int(1e9 / rate_hz)
        yield 1_000_000 + (true_ns - H0) / 1000, true_ns + latency_ns, true_ns


@pytest.mark.parametrize("jump_s, at_s, rejected", [(500, 60, 1), (3, 2, 1), (-500, 60, 1),
                                                    (-3, 2, 0), (0.3, 60, 1), (0.08, 2, 1)])
def test_a_corrupted_counter_value_changes_nothing(jump_s, at_s, rejected):
    """Far ahead or far behind, it is rejected; ahead by less than a second, it waits for a
    second value to agree and none does; a little behind, it looks like a late read and is
    accepted, but misplaces only itself."""
    fit = ClockFit(1000.0)
    errors = []
    for i, (dev, read, true) in enumerate(_clean_pairs(90)):
        if i == at_s * 100:
            fit.add(dev + jump_s * 1e6, read)
        fit.add(dev, read)
        if i > at_s * 100:
            errors.append(fit.to_host(dev) - true)
    # On the latency floor right after it (before the fit is ready) and ever after.
    assert max(abs(e) for e in errors) <= 50_000
    assert fit.ready and fit.summary()["bins"] > 80
    assert fit.n_rejected == rejected and fit.n_restarts == 0


def test_a_corrupted_first_value_is_outvoted():
    fit = ClockFit(1000.0)
    pairs = list(_clean_pairs(10))
    dev, read, _ = pairs[0]
    fit.add(dev + 3e6, read)  # nothing to judge the first value against: accepted
    verdicts = [fit.add(d, r) for d, r, _ in pairs[1:]]
    dev, _, true = pairs[-1]
    assert abs(fit.to_host(dev) - true) <= 50_000 and fit.ready
    # the good values are read 3 s late against it: accepted, and once they have outnumbered
    # it over 50 ms of host time (not in one burst, as a stall's backlog comes) they replace it
    first = verdicts.index("restarted")
    assert 1 <= first <= 6 and verdicts.count("restarted") == 1
    assert set(verdicts) - {"restarted"} == {"accepted"}


def test_stale_reads_after_a_stall_do_not_restart_an_established_fit():
    fit = ClockFit(1000.0)
    pairs = list(_clean_pairs(30))
    for dev, read, _ in pairs[:2000]:
        fit.add(dev, read)
    # The reader stalls for 1.5 s, then gets what the tty buffered in one read.
    stall_read = pairs[2150][1]
    verdicts = [fit.add(d, stall_read) for d, _, _ in pairs[2000:2150]]
    for dev, read, _ in pairs[2150:]:
        fit.add(dev, read)
    assert abs(fit.to_host(pairs[-1][0]) - pairs[-1][2]) <= 50_000
    # read up to 1.5 s late, but read: none is lost
    assert set(verdicts) == {"accepted"} and fit.n_rejected == fit.n_restarts == 0


@pytest.mark.parametrize("back_s, until_restart", [(9, "accepted"), (60, "rejected")])
def test_a_counter_restart_the_port_missed_restarts_the_fit(back_s, until_restart):
    """Gone back less than MAX_LATE_S, the values look read late; further, corrupted. Either
    way, after RESTART_S of it the fit starts over from them."""
    fit = ClockFit(1000.0)
    pairs = list(_clean_pairs(20))
    for dev, read, _ in pairs[:1000]:
        fit.add(dev, read)
    verdicts = [fit.add(d - back_s * 1e6, r) for d, r, _ in pairs[1000:]]
    dev, _, true = pairs[-1]
    assert abs(fit.to_host(dev - back_s * 1e6) - true) <= 50_000
    first = verdicts.index("restarted")
    assert set(verdicts[:first]) == {until_restart}
    assert set(verdicts[first + 1:]) == {"accepted"}
    assert 190 <= first <= 210  # RESTART_S at 100 values a second


def test_a_rejected_probe_is_not_used():
    fit = ClockFit(1000.0)
    for dev, read, _ in _clean_pairs(5):
        fit.add(dev, read)
    for k in range(MIN_PROBES):
        assert fit.add_probe(dev + 1e6 * (k + 2), read, read + 10_000) == "rejected"
    assert fit.n_probes_seen == MIN_PROBES and fit.correction_ns == 0.0


def test_a_reference_read_late_is_replaced_at_the_cost_of_one_value():
    fit = ClockFit(1000.0)
    pairs = list(_clean_pairs(10))
    dev, read, _ = pairs[0]
    fit.add(dev, read + 300_000_000)  # the first value waited 0.3 s in a buffer
    verdicts = [fit.add(d, r) for d, r, _ in pairs[1:]]
    assert verdicts[:2] == ["rejected", "accepted"] and set(verdicts[2:]) == {"accepted"}
    assert fit.n_restarts == 0
    dev, _, true = pairs[-1]
    assert abs(fit.to_host(dev) - true) <= 50_000


def test_a_pause_longer_than_the_window_keeps_the_last_fit():
    """The window emptied after 400 s without a pair: the map fell back to the nominal rate
    and a minimum from before the pause, and mapped times came out 58 ms early."""
    drift = -80e-6
    fit = ClockFit(1000.0, window_s=300.0)
    true = lambda i_us: H0 + int(i_us * 1000 / (1 + drift))  # host ns at device µs
    device = [k * 3_000_000 for k in range(40)]  # a line every 3 s for two minutes
    device += [device[-1] + 400_000_000 + k * 3_000_000 for k in range(1, 5)]  # after 400 s
    errors = []
    for i, d in enumerate(device):
        fit.add(d, true(d) + 50_000)
        if i >= 40:
            errors.append(abs(fit.to_host(d) - true(d)) / 1e6)
    assert max(errors) < 1.0, errors  # ms


@pytest.mark.parametrize("stall_at_s, stall_s", [(0.3, 3.0), (5.0, 4.0)])
def test_a_stall_early_in_a_connection_bends_neither_the_fit_nor_the_reference(stall_at_s,
                                                                               stall_s):
    """The backlog's bins, late by up to the stall, were half the fit's bins early on: the
    slope followed them and events came out seconds off (or a late value became the
    reference, and fresh ones 0.9 s early)."""
    fit = ClockFit(1000.0)
    drift = 60e-6
    t_s, worst_ms, verdicts = 0.0, 0.0, []
    while t_s < stall_at_s + stall_s + 20:
        stalled = stall_at_s <= t_s < stall_at_s + stall_s
        read_s = stall_at_s + stall_s + 1e-4 if stalled else t_s + 5e-4
        device = 1_000_000 + t_s * 1e6 * (1 + drift)
        verdicts.append(fit.add(device, H0 + int(read_s * 1e9)))
        if t_s > stall_at_s + stall_s + 1:
            worst_ms = max(worst_ms, abs(fit.to_host(device) - (H0 + t_s * 1e9)) / 1e6)
        t_s += 0.001
    assert "restarted" not in verdicts and worst_ms < 2.0, worst_ms
