"""
fj-bench's table and figures from given measurements (the benchmarks themselves are not run).

Targets are checked on both sides of each threshold; the graph figures are computed from a
hand-made analysis, CPU report and recording record whose answers are known.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import re
import time

import numpy as np
import pytest

from fj_control.tools.cli import bench
from fj_control.tools.cli.bench import (
    bench_environment,
    drift,
    figure,
    format_table,
    graph_figures,
    recording_loss,
    rss_growth,
    side_by_side,
    windows,
)


def _by_name(figures):
    return {f.name: f for f in figures}


def test_targets_on_both_sides_of_the_threshold():
    assert figure('s', 'x', 1.0, '<=', 1.0).ok is True
    assert figure('s', 'x', 1.0000001, '<=', 1.0).ok is False
    assert figure('s', 'x', 1499.9, '>=', 1500.0).ok is False
    assert figure('s', 'x', 0, '==', 0).ok is True
    assert figure('s', 'x', None, '<=', 1.0).ok is None  # not measured is not met
    assert figure('s', 'x', 3.0).ok is None and figure('s', 'x', 3.0).target == ''


def test_table_columns_align_and_mark_misses():
    lines = format_table([figure('graph events', 'CPU total, cores', 0.84, '<=', 1.2),
                          figure('lockstep', 'steps per second', 462.3, '>=', 1500.0),
                          figure('recorder', 'note', None, shown='19968 msg/s, 0 lost')])
    assert lines[0].split() == ['section', 'figure', 'measured', 'target', 'met']
    starts = [lines[0].index(h) for h in ('figure', 'measured', 'target')]
    for line in lines[2:]:
        for col in starts:
            assert line[col - 2:col] == '  ' and line[col] != ' '
    cells = [re.split(r'\s{2,}', line) for line in lines[2:]]
    assert cells[0] == ['graph events', 'CPU total, cores', '0.84', '<= 1.2', 'yes']
    assert cells[1] == ['lockstep', 'steps per second', '462.3', '>= 1500', 'NO']
    assert cells[2] == ['recorder', 'note', '19968 msg/s, 0 lost', '-']


def test_recording_loss_counts_gaps_and_unwritten_messages():
    record = {'received': json.dumps({'/a': 100, '/b': 50, '/diagnostics': 9}),
              'written': json.dumps({'/a': 100, '/b': 47, '/diagnostics': 9}),
              'publication_gaps': json.dumps({'/a': 2, '/b': 0, '/diagnostics': None}),
              'missed_before_subscription': json.dumps({'/a': 236, '/b': 0})}
    loss = recording_loss(record)
    assert loss == {'lost': 2 + 3, 'unknown_gaps': ['/diagnostics'], 'joined_late': 236,
                    'received': 159}


def test_graph_figures_from_given_measurements():
    analysis = {
        'loop_timing': {
            'controller': {'rate_hz': 998.0, 'period_p50': 1e-3, 'period_p99': 1.1e-3,
                           'period_max': 2e-3, 'late_share': 0.004, 'latency_p50': 2e-4,
                           'latency_p99': 9e-4, 'latency_max': 3e-3,
                           # 60,000 periods at 1 kHz: one minute with three periods over 5 ms
                           'periods': 60000, 'long_periods': 3},
            'plant': {'rate_hz': 1000.0, 'late_share': 0.01}},
        'metrics': {'bound_held': True, 'max_abs_error_after_T1': 6e-5,
                    'rms_error_after_T1': 3e-5}}
    cpu = {'nodes': {'plant': {'cores': 0.3}}, 'total': {'cores': 1.25}}
    host = {'steal_ms_per_s': 1.5, 'softirq_share': 0.031, 'spans_with_steal': 1,
            'spans': [{'start': 0.0, 'length': 0.0532, 'steal': 0.04},
                      {'start': 1.0, 'length': 0.006, 'steal': 0.0}]}
    got = _by_name(graph_figures('graph events', analysis, cpu, {'lost': 0},
                                 {'max_abs_error_after_T1': 3e-5, 'rms_error_after_T1': 1e-5},
                                 host))
    analysis['loop_timing']['controller']['rate_hz'] = 1000.0
    gaps = graph_figures('g', analysis, cpu, None, None, host)
    gaps = _by_name(gaps)['controller: periods over 5 ms, per minute']
    assert gaps.value == pytest.approx(3.0) and gaps.ok is False  # target: at most 2
    assert got['host: steal (all CPUs), ms per s'].value == 1.5
    assert got['host: softirq (all CPUs), % of one CPU'].value == pytest.approx(3.1)
    assert got['controller: longest period over 5 ms / host steal in it, ms'].value == (
        '53.2 / 40')
    assert got['controller: periods over 5 ms with host steal >= half their length'].value == 1
    assert _by_name(graph_figures('g', analysis, cpu, None, None))[
        'host: steal (all CPUs), ms per s'].value is None
    within = got['controller: periods within 1.2x nominal, %']
    assert abs(within.value - 99.6) < 1e-9 and within.ok is True
    assert got['state-to-command latency p99, ms'].ok is True
    assert got['state-to-command latency p50 / p99 / max, ms'].value == '0.2 / 0.9 / 3'
    assert got['CPU total, cores'].ok is False
    assert got['plant: CPU, cores'].value == 0.3
    assert got['estimator: CPU, cores'].value is None
    assert got['recorded messages lost'].ok is True
    assert got['max_abs_error_after_T1: graph / fj-simulate'].value == 2.0
    assert got['max_abs_error_after_T1: graph / fj-simulate'].ok is True
    assert got['rms_error_after_T1: graph / fj-simulate'].ok is False  # 3x
    assert got['estimator: period p50 / p99 / max, ms'].value is None
    merged = side_by_side({'a': [figure('a', 'x', 1), figure('a', 'y', 2)],
                           'b': [figure('b', 'x', 3)]})
    assert [(f.section, f.name) for f in merged] == [('a', 'x'), ('b', 'x'), ('a', 'y')]
    # A figure only one run has does not shift the others out of line.
    merged = side_by_side({'a': [figure('a', 'x', 1), figure('a', 'y', 2)],
                           'b': [figure('b', 'extra', 0), figure('b', 'x', 3),
                                 figure('b', 'y', 4)]})
    assert [(f.section, f.name) for f in merged] == [
        ('b', 'extra'), ('a', 'x'), ('b', 'x'), ('a', 'y'), ('b', 'y')]


def test_bench_environment_is_set_whatever_the_caller_has():
    env = bench_environment({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_DOMAIN_ID': '7',
                             'FJ_DOMAIN_ID': '42', 'PATH': '/usr/bin'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == '42'
    assert env['RMW_IMPLEMENTATION'] == 'rmw_fastrtps_cpp'
    own = bench_environment({'ROS_DOMAIN_ID': '7', 'PATH': '/usr/bin'})['ROS_DOMAIN_ID']
    assert 1 <= int(own) <= 100


def test_soak_rss_growth_from_given_samples():
    # RSS in KiB every 10 s: start-up growth before the warm-up, then +1 MiB over 120 s.
    samples = [(0.0, 10240), (10.0, 51200), (20.0, 61440), (80.0, 61952), (140.0, 62464)]
    g = rss_growth(samples, warmup=15.0)
    assert g['start_mib'] == 60.0 and g['end_mib'] == 61.0 and g['span_s'] == 120.0
    assert g['growth_mib'] == 1.0 and g['mib_per_min'] == 0.5
    assert rss_growth(samples, warmup=100.0) is None  # one sample left: no growth


def test_soak_windows_and_drift_from_given_periods():
    # 1 kHz for 60 s, then 2 ms periods for 60 s, then 30 s more (a short last window is
    # kept only if at least half a window long).
    period = np.concatenate([np.full(60000, 1e-3), np.full(30000, 2e-3), np.full(15000, 2e-3)])
    time = 1000.0 + np.cumsum(period)
    latency = np.where(time < 1060.0, 1e-3, 3e-3)
    series = windows({'time': time, 'period': period, 'latency': latency}, 1e-3, 60.0)
    assert [w['start_s'] for w in series] == [0.0, 60.0]
    assert series[0]['rate_hz'] == pytest.approx(1000.0, rel=1e-3)
    assert series[1]['rate_hz'] == pytest.approx(500.0, rel=1e-3)
    first, last, diff = drift(series, 'rate_hz')
    assert diff == pytest.approx(-500.0, rel=1e-3) and first > last
    assert drift(series, 'latency_p99')[2] == pytest.approx(2e-3)
    # Rows before ``start`` are left out: from 30 s on, the first window is 30 s at 1 kHz
    # and 30 s at 500 Hz, 45,000 periods in 60 s.
    late = windows({'time': time, 'period': period}, 1e-3, 60.0, start=1030.0)
    assert late[0]['periods'] == pytest.approx(45000, abs=2)
    assert late[0]['rate_hz'] == pytest.approx(750.0, rel=1e-3)
    assert drift([], 'rate_hz') == (None, None, None)


def test_cpu_ticks_of_this_process_agree_with_os_times():
    from fj_control.tools.cli.bench import cpu_ticks
    deadline = time.process_time() + 0.3
    while time.process_time() < deadline:
        pass  # burn some CPU so that the figure is not just start-up
    t = os.times()
    ticks = cpu_ticks(os.getpid())
    # Both are this process's user + system time; os.times() counts the same ticks.
    assert ticks / os.sysconf('SC_CLK_TCK') == pytest.approx(t.user + t.system, abs=0.05)
    assert cpu_ticks(2**22 + 12345) is None  # no such process


def test_steady_cores_is_ticks_over_time_per_node():
    from fj_control.tools.cli.bench import steady_cores
    first = {'plant': (8.0, 1000), 'controller': (8.1, 500), 'gone': (8.0, 1)}
    last = {'plant': (28.0, 1800), 'controller': (28.1, 1500)}
    cores = steady_cores(first, last, 100.0)
    assert cores == {'plant': pytest.approx(800 / 100 / 20.0),
                     'controller': pytest.approx(1000 / 100 / 20.0)}


# -- live: one run's verdict from its steps -----------------------------------------------------

def _live_series(n=3000, dt=1e-3, rho_inf=0.02):
    t = np.arange(n) * dt
    bound = np.maximum(rho_inf, 1.0 - t)  # rho_inf from t = 0.98 s
    return {'time': t, 'error': 0.5 * bound * np.cos(20 * t), 'bound': bound.copy(),
            'widened_bound': bound.copy(), 'torque': 40.0 * np.sin(3 * t)}


def test_live_verdict_of_a_run_inside_its_bound():
    v = bench.live_verdict(_live_series(), torque_limit=100.0, final_bound=0.02)
    assert v['held'] and v['recovered'] and not v['diverged'] and v['torque_ok']
    assert v['outside'] == 0 and v['steps'] == 3000
    assert v['max_abs_torque'] == pytest.approx(40.0, rel=1e-3)


def test_live_verdict_judges_the_bound_in_force_the_tail_and_the_torque():
    s = _live_series()
    s['error'][1500] = 0.03  # beyond rho_inf = 0.02 ...
    v = bench.live_verdict(s, 100.0, 0.02)
    assert not v['held'] and v['outside'] == 1 and v['recovered'] and not v['diverged']
    s['widened_bound'][1500] = 0.05  # ... but inside the widened bound in force
    assert bench.live_verdict(s, 100.0, 0.02)['held']
    s['error'][-10] = 0.021  # the last second not inside rho_inf: not recovered, diverged
    v = bench.live_verdict(s, 100.0, 0.02)
    assert v['diverged'] and not v['recovered'] and not v['held']
    s = _live_series()
    s['bound'][-500:] = 0.3  # a restart 0.5 s before the end: rho not back at rho_inf
    s['widened_bound'][-500:] = 0.3
    v = bench.live_verdict(s, 100.0, 0.02)
    assert v['held'] and not v['recovered'] and not v['diverged']
    s['error'][7] = np.nan
    assert bench.live_verdict(s, 100.0, 0.02)['diverged']
    assert not bench.live_verdict(_live_series(), 39.0, 0.02)['torque_ok']


def test_live_figures_count_the_runs_and_compare_the_targets():
    ok = {'steps': 10, 'held': True, 'diverged': False, 'recovered': True,
          'max_abs_torque': 60.0, 'bound_restarts': 0, 'saturation_restarts': 1, 'faults': 0,
          'rate_hz': 990.0, 'lost': 0}
    bad = {**ok, 'held': False, 'max_abs_torque': 100.0, 'bound_restarts': 2, 'rate_hz': 950.0}
    figures = {f.name: f for f in bench.live_figures('live', [ok, bad, {'run': 'x'}], 3,
                                                     100.0, idle=True)}
    analysed = figures['runs analysed (of 3)']
    assert analysed.value == 2 and analysed.ok is False
    held = figures['runs with the bound held at every step']
    assert held.value == 1 and held.ok is False
    assert figures['runs diverged (last 1 s not inside rho_inf)'].ok is True
    assert figures['max |torque| over the runs, N m'].value == 100.0
    assert figures['max |torque| over the runs, N m'].ok is True
    restarts = figures['restarts (all) / of them after a stall, faults (total)']
    assert restarts.value == '2 / 2 / 0'
    assert figures['controller rate min / max, Hz'].value == '950 / 990'


def test_lockstep_runs_each_layout_without_and_with_the_realtime_options(monkeypatch, tmp_path):
    # fj-run is not started: each command is recorded and answered by a fake bag whose
    # analysed plant rate is known, so that the labels, the flags and the targets are checked.
    commands = []

    def fake_run(cmd, env, log, timeout):
        commands.append(cmd)
        record = Path(cmd[cmd.index('--record') + 1])
        record.mkdir(parents=True)
        (record / 'metadata.yaml').write_text('{}')
        return 0

    rates = iter([700.0, 1600.0, 1600.0, 2600.0])

    class Analysis:
        def __init__(self, path):
            self.results = {'loop_timing': {'plant': {'rate_hz': next(rates)}},
                            'metrics': {'bound_held': True}}

    monkeypatch.setattr(bench, '_run', fake_run)
    monkeypatch.setattr('fj_control.tools.analyze.analyze_bag', Analysis)
    figures = bench.bench_lockstep(argparse.Namespace(lockstep_duration=5.0))
    flags = [('--composed' in c, '--realtime' in c) for c in commands]
    assert flags == [(False, False), (True, False), (False, True), (True, True)]
    rate = {f.section: (f.value, f.ok) for f in figures if f.name.startswith('steps per second')}
    assert rate == {'lockstep': (700.0, False), 'lockstep composed': (1600.0, False),
                    'lockstep rt': (1600.0, True), 'lockstep composed rt': (2600.0, True)}


def test_sched_trace_figures_from_a_given_table():
    from fj_control.tools.schedtrace import HOPS, PLANT_INTERVAL
    hops = {h: {'p50': 2.5e-4, 'p99': 4.5e-4, 'max': 1.5e-3} for h in (*HOPS, PLANT_INTERVAL)}
    table = {'periods': 1000, 'late': 30, 'late_from_work': 12, 'hops': hops,
             'late_by_hop': {PLANT_INTERVAL: 5, **dict.fromkeys(HOPS, 5)},
             'late_growth': {PLANT_INTERVAL: 4e-5, **dict.fromkeys(HOPS, 6e-5)}}
    got = _by_name(bench.sched_figures('g', table))
    assert got['sched trace: command periods within 1.2x nominal, %'].value == pytest.approx(97.0)
    assert got['sched trace: periods late from the work alone, %'].value == pytest.approx(1.2)
    assert got['sched trace: main work p50 / p99 / max, us'].value == '250 / 450 / 1500'
    assert got['sched trace: late periods, mean growth per term, us'].value.startswith(
        'plant wake interval +40, plant work +60')
    assert [f.name for f in bench.sched_figures('g', {'note': 'perf not installed'})] == [
        'sched trace: perf not installed']


def test_answered_share_and_the_gap_targets_idle_and_beside_the_hog():
    analysis = {'loop_timing': {
        'controller': {'rate_hz': 994.0, 'period_max': 0.0201, 'periods': 60000,
                       'long_periods': 2},
        'plant': {'rate_hz': 1000.0}}}
    idle = _by_name(graph_figures('g', analysis, None, None, None))
    hog = _by_name(graph_figures('g + hog', analysis, None, None, None, beside_hog=True))
    answered = "controller: samples answered (its rate / the plant's), %"
    assert idle[answered].value == pytest.approx(99.4)
    assert idle[answered].ok is False and hog[answered].ok is True  # 99.5 idle, 99 beside
    assert idle['controller: periods over 5 ms, per minute'].ok is True  # 2 in one minute
    assert 'controller: longest period, ms' not in idle
    assert hog['controller: longest period, ms'].value == pytest.approx(20.1)
    assert hog['controller: longest period, ms'].ok is False  # over 20 ms
    assert 'controller: periods over 5 ms, per minute' not in hog


def test_a_json_report_renders_as_one_markdown_table_with_ratios_to_a_baseline():
    def fig(section, name, value, target='', ok=None):
        return {'section': section, 'name': name, 'value': value, 'target': target, 'ok': ok}
    report = {'machine': 'x86_64, 2 CPUs', 'sections': ['graph'], 'commit': 'abc1234',
              'date': '2026-12-25 09:00 UTC',
              'figures': [fig('graph rt', 'CPU total, cores', 1.5, '<= 1.2', False),
                          fig('graph rt + hog', 'CPU total, cores', 1.1, '<= 1.2', True),
                          fig('graph rt', 'period p50 / p99 / max, ms', '1 / 1.3 / 4'),
                          fig('graph rt + hog', 'bound held', True)]}
    baseline = {'commit': 'old0001', 'date': '2026-12-22 10:00 UTC',
                'figures': [fig('graph rt', 'CPU total, cores', 1.2)]}
    lines = bench.render_markdown(report, baseline).splitlines()
    assert lines[0] == ('## fj-bench graph — commit abc1234, date 2026-12-25 09:00 UTC, '
                        'x86_64, 2 CPUs')
    assert lines[2] == 'Ratios (x) to commit old0001, date 2026-12-22 10:00 UTC.'
    assert lines[4:6] == ['| figure | graph rt | graph rt + hog | target |', '|---|---|---|---|']
    assert lines[6] == '| CPU total, cores | 1.5 (x1.25) missed | 1.1 | <= 1.2 |'
    assert lines[7] == '| period p50 / p99 / max, ms | 1 / 1.3 / 4 |  |  |'
    assert lines[8] == '| bound held |  | yes |  |'
    steps = [fig('lockstep', 'steps/s', 1050.0, '>= 1500', False),
             fig('lockstep composed', 'steps/s', 2700.0, '>= 2500', True),
             fig('lockstep rt', 'steps/s', 1579.0, '>= 1500', True)]
    assert bench.render_markdown({'figures': steps}).splitlines()[4] == (
        '| steps/s | 1050 missed | 2700 | 1579 | >= 1500 / >= 2500 |')
    older = bench.render_markdown({'figures': []}).splitlines()[0]
    assert older == ('## fj-bench  — commit not recorded, date not recorded, machine not '
                     'recorded')
