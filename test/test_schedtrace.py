"""
The scheduler trace's hop table, from a ``perf sched timehist -w`` text made by hand.

Every chain of the synthetic trace has known hop lengths; one period is made late by a
known growth of one hop, so the table's statistics and its attribution are exact.
"""

from __future__ import annotations

import numpy as np
import pytest

from fj_control.tools.schedtrace import (
    command_chains,
    hop_table,
    HOPS,
    parse_timehist,
    PLANT_INTERVAL,
    WORK_HOPS,
)

PLANT, PLANT_RX, CTL, CTL_RX, EST_RX = 100, 101, 200, 201, 301
THREADS = {PLANT: (PLANT, 'plant'), PLANT_RX: (PLANT, 'dds.udp.7000'),
           102: (PLANT, 'dds.ev.0'), CTL: (CTL, 'controller'), CTL_RX: (CTL, 'dds.udp.7004')}
NAMES = {PLANT: 'plant[100]', PLANT_RX: 'dds.udp.7000[101/100]', CTL: 'controller[200]',
         CTL_RX: 'dds.udp.7004[201/200]', EST_RX: 'dds.udp.7003[301/300]',
         102: 'dds.ev.0[102/100]'}
# Hop lengths, s: plant work, receive delay, receive work, main delay, main work.
BASE = (250e-6, 20e-6, 10e-6, 20e-6, 250e-6)


def _wake(t, waker, wakee):
    return f'{t:15.6f} [0000]  {NAMES[waker]:30}  awakened: {NAMES[wakee]}'


def _run(end, task, run_s):
    return f'{end:15.6f} [0001]  {NAMES[task]:30}  {0.0:9.3f}  {0.0:9.3f}  {run_s * 1e3:9.3f}'


def _trace(periods=10, late_at=5, late_hop=1, growth=480e-6):
    lines = ['           time    cpu  task name    wait time  sch delay   run time',
             '---------  ------  ---------  ---------  ---------  ---------']
    for k in range(periods):
        hops = list(BASE)
        if k == late_at:
            hops[late_hop] += growth
        start = 10.0 + k * 1e-3
        send = start + hops[0]
        lines.append(_wake(send - 30e-6, PLANT, EST_RX))  # the estimator is served first
        lines.append(_wake(send, PLANT, CTL_RX))
        lines.append(_run(send + 20e-6, PLANT, send + 20e-6 - start))
        rx = send + hops[1]
        woken = rx + hops[2]
        lines.append(_wake(woken, CTL_RX, CTL))
        lines.append(_run(woken + 5e-6, CTL_RX, woken + 5e-6 - rx))
        main = woken + hops[3]
        command = main + hops[4]
        lines.append(_wake(command - 100e-6, CTL, 102))  # not a data receiver
        lines.append(_wake(command, CTL, PLANT_RX))
        lines.append(_run(command + 30e-6, CTL, command + 30e-6 - main))
    return lines


def test_every_command_is_traced_back_to_the_joint_state_it_answers():
    chains = command_chains(parse_timehist(_trace()), THREADS, PLANT, CTL)
    assert chains.shape == (10, 6)
    hops = chains[:, 1:] - chains[:, :-1]
    late = [5]
    normal = [k for k in range(10) if k not in late]
    np.testing.assert_allclose(hops[normal], [BASE] * 9, rtol=0, atol=1e-9)
    assert hops[5, 1] == pytest.approx(BASE[1] + 480e-6, abs=1e-9)


@pytest.mark.parametrize('late_hop', range(len(HOPS)))
def test_a_late_period_is_put_down_to_the_hop_that_grew(late_hop):
    chains = command_chains(parse_timehist(_trace(late_hop=late_hop)), THREADS, PLANT, CTL)
    table = hop_table(chains, 1e-3)
    assert table['periods'] == 9 and table['late'] == 1  # 1.48 ms, then 0.52 ms: not late
    # Late from the work alone only where the grown hop is a thread's work, not a wait.
    assert table['late_from_work'] == (1 if HOPS[late_hop] in WORK_HOPS else 0)
    assert table['late_by_hop'][HOPS[late_hop]] == 1
    assert sum(table['late_by_hop'].values()) == 1
    # The terms add up to the excess over the nominal period: 480 us, all in one hop.
    assert table['late_growth'][HOPS[late_hop]] == pytest.approx(480e-6, abs=1e-9)
    assert sum(table['late_growth'].values()) == pytest.approx(480e-6, abs=1e-9)
    assert table['hops'][PLANT_INTERVAL]['p50'] == pytest.approx(1e-3, abs=1e-9)
    assert table['hops'][HOPS[late_hop]]['max'] == pytest.approx(BASE[late_hop] + 480e-6,
                                                                 abs=1e-9)


def test_a_late_wake_up_of_the_plant_is_its_own_term():
    lines = _trace(growth=0.0)
    # Every line from period 6 on 400 us later: the plant's timer woke late once.
    shifted = lines[:2] + [_shift(line, 400e-6) if i >= 2 + 6 * 8 else line
                           for i, line in enumerate(lines[2:], start=2)]
    table = hop_table(command_chains(parse_timehist(shifted), THREADS, PLANT, CTL), 1e-3)
    assert table['late'] == 1 and table['late_by_hop'][PLANT_INTERVAL] == 1
    assert table['late_from_work'] == 0
    assert table['late_growth'][PLANT_INTERVAL] == pytest.approx(400e-6, abs=1e-9)


def _shift(line, dt):
    time, rest = line[:15], line[15:]
    return f'{float(time) + dt:15.6f}{rest}'


def test_a_trace_without_the_chain_gives_an_empty_table():
    chains = command_chains(parse_timehist(_trace()[:2]), THREADS, PLANT, CTL)
    assert chains.shape == (0, 6)
    assert hop_table(chains, 1e-3) == {'periods': 0, 'late': 0, 'late_from_work': 0,
                                       'hops': {}, 'late_by_hop': {}, 'late_growth': {}}
