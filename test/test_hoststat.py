"""
The host's accounting: /proc/stat parsed, sampled and attributed to long periods.

Texts and sample series are made by hand with known increments.
"""

from __future__ import annotations

import time

import pytest

from fj_control.tools.hoststat import (
    accrued_in,
    CpuTimes,
    host_summary,
    HostSample,
    HostSampler,
    parse_cpu_times,
)

STAT = """cpu  841925 0 161431 875957 1953 7 11562 895 0 0
cpu0 381471 0 77528 482173 510 3 5582 448 0 0
cpu1 460454 0 83903 393784 1442 4 5980 447 0 0
intr 1 2 3
"""
TICK = 0.01  # s: SC_CLK_TCK = 100


def test_the_cpu_line_is_summed_over_cpus_and_converted_to_seconds():
    t = parse_cpu_times(STAT, 100.0)
    assert t == CpuTimes(irq=0.07, softirq=115.62, steal=8.95)


@pytest.mark.parametrize('text, what', [('cpu0 1 2 3 4 5 6 7 8\n', 'no cpu line'),
                                        ('cpu 1 2 3 4 5 6 7\n', '7 fields, 8 needed')])
def test_a_stat_text_without_the_fields_is_refused_naming_what_is_missing(text, what):
    with pytest.raises(ValueError, match=what):
        parse_cpu_times(text, 100.0)


def _series(steal_at: dict[float, float], until: float, step: float = 0.005):
    """Return samples every ``step`` s from 0; ``steal_at`` adds steal (s) at those times."""
    out, steal, k = [], 0.0, 0
    while k * step <= until + 1e-12:
        t = round(k * step, 9)
        steal += steal_at.get(t, 0.0)
        out.append(HostSample(t, CpuTimes(irq=0.0, softirq=0.5 * t, steal=steal)))
        k += 1
    return out


def test_steal_is_attributed_to_the_span_it_accrued_in_within_one_tick():
    samples = _series({0.5: 0.03, 0.52: 0.02, 1.2: 0.01}, until=2.0)
    # A 40 ms span [0.49, 0.53]: both increments; the one at 1.2 s is far away.
    assert accrued_in(samples, 0.49, 0.53, 'steal', TICK) == pytest.approx(0.05)
    # An increment reported up to one tick after the span still counts, two ticks not.
    assert accrued_in(samples, 1.18, 1.19, 'steal', TICK) == pytest.approx(0.01)
    assert accrued_in(samples, 1.17, 1.18, 'steal', TICK) == 0.0
    assert accrued_in(samples, 0.0, 2.0, 'softirq', TICK) == pytest.approx(1.0)


def test_summary_rates_and_the_spans_the_host_took():
    samples = _series({0.5: 0.03, 1.2: 0.002}, until=2.0)
    s = host_summary(samples, [[0.47, 0.52], [1.19, 1.2], [1.6, 1.607]], 1.0 / TICK)
    assert s['duration'] == pytest.approx(2.0)
    assert s['steal_ms_per_s'] == pytest.approx(1e3 * 0.032 / 2.0)
    assert s['softirq_share'] == pytest.approx(0.5) and s['irq_share'] == 0.0
    assert [r['steal'] for r in s['spans']] == pytest.approx([0.03, 0.002, 0.0])
    # 30 ms of a 50 ms span, 2 of 10 ms, none of 7 ms: one span the host's.
    assert s['spans_with_steal'] == 1
    assert host_summary(samples[:1], None, 100.0)['steal_ms_per_s'] is None


def test_the_sampler_samples_on_entry_during_and_on_exit(tmp_path):
    stat = tmp_path / 'stat'
    stat.write_text(STAT)
    clock = iter(range(10**6)).__next__
    with HostSampler(interval=0.001, path=stat, clock=lambda: float(clock()),
                     ticks_per_s=100.0) as sampler:
        deadline = time.monotonic() + 10.0
        while len(sampler.samples) < 5 and time.monotonic() < deadline:
            time.sleep(0.001)
    times = [s.time for s in sampler.samples]
    assert times == sorted(times) and len(times) >= 6
    assert all(s.times == parse_cpu_times(STAT, 100.0) for s in sampler.samples)
    with HostSampler(interval=0.001, path=tmp_path / 'absent') as absent:
        time.sleep(0.01)
    assert absent.samples == []
    with pytest.raises(ValueError, match='interval'):
        HostSampler(interval=0.0)
