"""
fj-analyze on loop telemetry and diagnostics, and the lockstep pairing of the Float64 topics.

The statistics (:mod:`fj_control.core.loop_metrics`) are checked on sequences with known answers
(order statistics of 1..101, a known number of late periods); the analyser on bags written by
our own writer with synthetic ``loop_timing`` batches of differing length and ``/diagnostics``,
against the statistics of the rows as generated.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from telemetry_bag import diagnostics, loop_timing

from fj_control.bag import BagWriter
from fj_control.config.topics import (
    CLOCK,
    clock,
    DIAGNOSTIC_ARRAY,
    FLOAT64,
    float64,
    FLOAT64_ARRAY,
    JOINT_STATE,
    joint_state,
    PERFORMANCE_COLUMNS,
    row_batch,
    TIMING_COLUMNS,
    TRUTH_COLUMNS,
)
from fj_control.core.loop_metrics import (
    distribution,
    late_periods,
    loop_timing_statistics,
    MAX_LISTED_SPANS,
)
from fj_control.core.metrics import compute_metrics, estimator_metrics
from fj_control.tools.analyze import AnalysisError, analyze_bag, write_outputs
from fj_control.tools.analyze.cdr import decode_timing
from fj_control.tools.analyze.load import RawTopic

PERIOD = 1e-3
T0 = 1_700_000_000_000_000_000


# -- the statistics --------------------------------------------------------------------------

def test_distribution_order_statistics_of_a_known_sequence():
    x = np.arange(1.0, 102.0)  # 1..101: the p-th percentile is 1 + p (linear interpolation)
    rng = np.random.default_rng(0)
    d = distribution(np.concatenate([rng.permutation(x), [np.nan, np.inf]]), 'age')
    assert d['age_samples'] == 101
    assert (d['age_min'], d['age_p50'], d['age_p99'], d['age_max']) == (1.0, 51.0, 100.0, 101.0)
    assert d['age_mean'] == pytest.approx(51.0)
    assert distribution(np.array([np.nan]), 'age')['age_p99'] is None


def test_late_share_counts_exactly_the_periods_beyond_1_2_nominal():
    periods = np.full(2000, PERIOD)
    late = [3, 500, 501, 1999]
    periods[late] = 1.5 * PERIOD
    periods[[10, 11]] = 1.2 * PERIOD  # on the threshold: not late
    periods[20] = 1.2000001 * PERIOD  # just beyond: late
    s = loop_timing_statistics({'period': periods}, PERIOD)
    assert s['late_periods'] == late_periods(periods, PERIOD) == 5
    assert s['late_share'] == 5 / 2000
    assert s['rate_hz'] == pytest.approx(1.0 / periods.mean())
    assert s['period_max'] == 1.5 * PERIOD
    assert 'latency_p99' not in s  # only the columns given
    assert loop_timing_statistics({'period': periods}, None)['late_share'] is None


def test_long_periods_are_counted_and_spanned_from_their_end_time():
    periods = np.full(1000, PERIOD)
    periods[[100, 700]] = [0.005, 0.0051]  # 5 ms exactly is not long; just beyond is
    periods[[300, 301]] = [0.024, np.nan]  # NaN: no period
    end = T0 * 1e-9 + np.cumsum(np.nan_to_num(periods))
    s = loop_timing_statistics({'time': end, 'period': periods}, PERIOD)
    assert s['long_periods'] == 2
    expected = [[end[300] - 0.024, end[300]], [end[700] - 0.0051, end[700]]]
    np.testing.assert_allclose(s['long_period_spans'], expected, rtol=0, atol=1e-6)
    assert loop_timing_statistics({'period': periods}, PERIOD)['long_period_spans'] is None
    many = np.full(MAX_LISTED_SPANS + 5, 0.01)
    listed = loop_timing_statistics({'time': np.cumsum(many), 'period': many}, PERIOD)
    assert listed['long_periods'] == MAX_LISTED_SPANS + 5
    assert len(listed['long_period_spans']) == MAX_LISTED_SPANS


def test_non_positive_and_missing_periods_are_not_periods():
    s = loop_timing_statistics({'period': np.array([np.nan, 0.0, PERIOD, 3 * PERIOD]),
                                'input_age': np.array([np.nan, 1e-4, 2e-4, 3e-4])}, PERIOD)
    assert s['periods'] == 2 and s['late_periods'] == 1 and s['late_share'] == 0.5
    assert s['input_age_samples'] == 3 and s['input_age_max'] == 3e-4


# -- decoding and the analyser ---------------------------------------------------------------

def _rows(node, n, rng, k0):
    cols = TIMING_COLUMNS[node]
    rows = np.empty((n, len(cols)))
    rows[:, 0] = T0 * 1e-9 + (k0 + np.arange(n)) * PERIOD
    rows[:, 1] = rng.uniform(0.9, 1.1, n) * PERIOD
    for j in range(2, len(cols)):
        rows[:, j] = rng.uniform(0.0, 0.5, n) * PERIOD
    return rows


def _write_control_topics(writer, n, log_ns, error, bound, torque):
    for name in ('tracking_error', 'performance_bound', 'torque_command'):
        writer.add_topic('/' + name, FLOAT64)
    for i in range(n):
        writer.write_message('/tracking_error', float64(error[i]), int(log_ns[0][i]))
        writer.write_message('/performance_bound', float64(bound[i]), int(log_ns[1][i]))
        writer.write_message('/torque_command', float64(torque[i]), int(log_ns[2][i]))


@pytest.fixture
def telemetry_bag(tmp_path):
    """1 s at 1 kHz: control topics, loop_timing of plant (equal batches) and controller."""
    rng = np.random.default_rng(1)
    path = tmp_path / 'bag'
    n = 1000
    grid = T0 + np.arange(n) * 1_000_000
    t = np.arange(n) * PERIOD
    expected = {}
    with BagWriter(path) as writer:
        writer.add_metadata('fj', {'clock_mode': 'wall', 'source': 'test'})
        writer.add_metadata('parameters/controller', {'rate_hz': '1000.0'})
        writer.add_metadata('parameters/plant', {'rate_hz': '500.0'})
        _write_control_topics(writer, n, (grid, grid + 1000, grid + 2000), 0.01 * np.sin(t),
                              np.full(n, 0.5), np.cos(t))
        writer.add_topic('/controller/loop_timing', FLOAT64_ARRAY)
        writer.add_topic('/plant/loop_timing', FLOAT64_ARRAY)
        writer.add_topic('/diagnostics', DIAGNOSTIC_ARRAY)
        for node, sizes in (('controller', (100, 97, 103, 1, 0, 99)), ('plant', (50,) * 7)):
            blocks, k = [], 0
            for b, size in enumerate(sizes):
                rows = _rows(node, size, rng, k)
                if node == 'controller' and b == 2:
                    rows[[5, 6, 7], 1] = 1.3 * PERIOD  # three late periods
                k += size
                blocks.append(rows)
                writer.write_message(f'/{node}/loop_timing',
                                     loop_timing(rows, TIMING_COLUMNS[node]),
                                     int(T0 + (b + 1) * 100_000_000))
            expected[node] = np.concatenate(blocks)
        for i in range(3):
            writer.write_message('/diagnostics', diagnostics(T0 + i * 10**9, [
                (2 if i == 1 else 0, '/controller', f'status {i}',
                 {'rate_hz': f'{999 + i}', 'rejected_joint_states_nan': str(i)}),
                (1, '/plant', 'late', {'fault': 'none'})]), T0 + i * 10**9)
    return path, expected


def _raw(datas, uniform):
    times = np.arange(len(datas), dtype=np.int64)
    if uniform:
        rows = np.stack([np.frombuffer(d, np.uint8) for d in datas])
        return RawTopic('/x/loop_timing', FLOAT64_ARRAY, times, times, rows=rows)
    return RawTopic('/x/loop_timing', FLOAT64_ARRAY, times, times, messages=list(datas))


def test_decode_timing_uniform_and_per_batch_paths_agree(tmp_path):
    rng = np.random.default_rng(2)
    cols = TIMING_COLUMNS['controller']
    batches = [_rows('controller', 40, rng, 40 * i) for i in range(5)]
    with BagWriter(tmp_path / 'enc') as writer:
        datas = [writer.encode(FLOAT64_ARRAY, loop_timing(b, cols)) for b in batches]
        other = writer.encode(FLOAT64_ARRAY, loop_timing(batches[0][:, :2], cols[:2]))
    fast, slow = decode_timing(_raw(datas, True)), decode_timing(_raw(datas, False))
    assert fast.columns == slow.columns == cols
    assert np.array_equal(fast.rows, np.concatenate(batches))  # bit exact
    assert np.array_equal(slow.rows, fast.rows)
    mixed = decode_timing(_raw(datas[:2] + [other], False))  # other columns: left out
    assert (mixed.batches, mixed.skipped, mixed.rows.shape) == (2, 1, (80, 4))


def test_analyser_reports_loop_timing_per_node(telemetry_bag, tmp_path):
    path, expected = telemetry_bag
    r = analyze_bag(path).results
    timing = r['loop_timing']
    assert set(timing) == {'controller', 'plant'}
    for node, rows in expected.items():
        cols = TIMING_COLUMNS[node]
        got = timing[node]
        assert got['columns'] == list(cols)
        assert got['periods'] == rows.shape[0]
        assert got['period_p99'] == pytest.approx(np.percentile(rows[:, 1], 99))
        assert got['period_max'] == rows[:, 1].max()
        assert got['input_age_p50'] == pytest.approx(np.median(rows[:, 2]))
    # Nominal periods from each node's own rate_hz: the plant's 2 ms makes nothing late.
    assert timing['controller']['late_periods'] == 3
    assert timing['controller']['late_share'] == pytest.approx(3 / expected['controller'].shape[0])
    assert timing['plant']['nominal_period'] == pytest.approx(2e-3)
    assert timing['plant']['late_periods'] == 0
    assert timing['controller']['latency_max'] == expected['controller'][:, 3].max()
    assert 'latency_p50' not in timing['plant']
    diag = r['diagnostics']
    assert diag['/controller']['message'] == 'status 2'  # the last one
    assert diag['/controller']['values']['rate_hz'] == '1001'
    assert (diag['/controller']['level'], diag['/controller']['worst_level']) == (0, 2)
    assert diag['/controller']['statuses'] == 3 and diag['/plant']['level'] == 1
    files = write_outputs([analyze_bag(path)], tmp_path / 'out', plots=False)
    doc = json.loads(files['json'].read_text())
    assert doc['bags'][0]['loop_timing']['controller']['late_periods'] == 3
    report = files['report'].read_text()
    assert '### Loop timing (telemetry)' in report and '| `controller` |' in report
    assert 'rejected_joint_states_nan 2' in report and '| `/plant` | WARN |' in report


def test_lockstep_bag_pairs_by_order_on_the_step_grid(tmp_path):
    # A lockstep recording logs at the /clock in force on reception: a step off at times.
    rng = np.random.default_rng(3)
    n = 2000
    grid = T0 + np.arange(n, dtype=np.int64) * 1_000_000
    logs = [grid + 1_000_000 * rng.choice([-1, 0, 0, 0, 1], n) for _ in range(3)]
    logs = [np.maximum.accumulate(np.clip(x, grid[0], None)) for x in logs]
    t = np.arange(n) * PERIOD
    error = 0.3 * np.exp(-t) * np.sin(7 * t)
    bound = (1.0 - 0.98 * np.minimum(t / 0.5, 1.0))
    torque = 40 * np.cos(3 * t)
    path = tmp_path / 'lockstep'
    with BagWriter(path) as writer:
        writer.add_metadata('fj', {'clock_mode': 'lockstep', 'source': 'test'})
        writer.add_metadata('parameters/controller', {'rate_hz': '1000.0',
                                                      'performance.settling_time': '0.5'})
        _write_control_topics(writer, n, logs, error, bound, torque)
        writer.add_topic('/clock', CLOCK)
        for ns in grid:
            writer.write_message('/clock', clock(int(ns)), int(ns))
    r = analyze_bag(path).results
    assert r['prescribed_performance']['unpaired_samples'] == 0
    assert any('t on the step grid' in note for note in r['notes'])
    want = compute_metrics(t, error, bound, torque, 0.5)
    for key in ('max_abs_error_after_T1', 'rms_error_after_T1', 'iae', 'bound_violation_samples',
                'first_bound_exit_time', 'rms_torque'):
        assert r['metrics'][key] == pytest.approx(want[key], rel=1e-12), key


# -- the controller's performance rows ------------------------------------------------------

def _control_signals(n):
    t = np.arange(n) * PERIOD
    error = 0.03 * np.exp(-4 * t) * np.cos(9 * t)
    bound = 0.02 + 0.98 * np.exp(-6 * t)
    widened = bound + np.where((t > 0.4) & (t < 0.45), 0.01, 0.0)
    torque = 120.0 * np.sin(5 * t)  # clamped by no one: the metrics only count it
    return t, error, bound, widened, torque


def _performance_bag(path, n, batch, columns=PERFORMANCE_COLUMNS, extra=None):
    """Write a bag whose steps are controller/performance rows, ``batch`` rows a message."""
    t, error, bound, widened, torque = _control_signals(n)
    stamps = T0 + np.arange(n) * 1_000_000
    table = np.column_stack([stamps * 1e-9, error, bound, 0.5 * error / bound, widened,
                             torque])[:, [PERFORMANCE_COLUMNS.index(c) for c in columns]]
    with BagWriter(path) as writer:
        writer.add_metadata('fj', {'clock_mode': 'wall', 'source': 'test'})
        writer.add_metadata('parameters/controller', {'rate_hz': '1000.0'})
        writer.add_topic('/controller/performance', FLOAT64_ARRAY)
        writer.add_topic('/torque_command', FLOAT64)
        for k in range(n):  # the command arrives 0.3 ms after its joint state
            writer.write_message('/torque_command', float64(torque[k]),
                                 int(stamps[k]) + 300_000)
        for k in range(0, n, batch):
            rows = table[k:k + batch]
            writer.write_message('/controller/performance', row_batch(rows.tolist(), columns),
                                 int(stamps[min(k + batch, n) - 1]) + 500_000)
        if extra is not None:
            extra(writer, stamps)


def _per_step_bag(path, n):
    """Write the same steps as Float64 topics (telemetry per_step), logged 0.1-0.3 ms late."""
    t, error, bound, widened, torque = _control_signals(n)
    grid = T0 + np.arange(n) * 1_000_000
    with BagWriter(path) as writer:
        writer.add_metadata('fj', {'clock_mode': 'wall', 'source': 'test'})
        writer.add_metadata('parameters/controller', {'rate_hz': '1000.0'})
        writer.add_topic('/widened_bound', FLOAT64)
        _write_control_topics(writer, n, (grid + 100_000, grid + 200_000, grid + 300_000),
                              error, bound, torque)
        for k in range(n):
            writer.write_message('/widened_bound', float64(widened[k]), int(grid[k]) + 150_000)


def test_performance_rows_and_per_step_topics_give_the_same_analysis(tmp_path):
    n = 1500
    _performance_bag(tmp_path / 'rows', n, batch=100)
    _per_step_bag(tmp_path / 'topics', n)
    rows = analyze_bag(tmp_path / 'rows')
    topics = analyze_bag(tmp_path / 'topics')
    # Independent: the metrics of the generated signals on their own grid.
    t, error, bound, widened, torque = _control_signals(n)
    expected = compute_metrics(t, error, bound, torque, 0.5)
    for key in ('max_abs_error_after_T1', 'rms_error_after_T1', 'bound_held',
                'max_abs_torque', 'rms_torque', 'bound_violation_samples'):
        assert rows.results['metrics'][key] == pytest.approx(expected[key], rel=1e-12), key
        assert topics.results['metrics'][key] == pytest.approx(expected[key], rel=1e-12), key
    # A stamp of the epoch as float64 seconds (ns * 1e-9: the int's conversion and the
    # product each round; 2**-22 s is the spacing there) is within about 0.4 us; t is the
    # difference of two.
    np.testing.assert_allclose(rows.series['time'], t, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(rows.series['widened_bound'], widened)
    assert rows.results['widening'] == pytest.approx(topics.results['widening'], abs=1e-6)
    assert rows.results['prescribed_performance']['unpaired_samples'] == 0
    assert rows.results['time_base'].startswith('t = joint-state stamp')
    assert topics.results['time_base'].startswith('t = log time')
    # The batches are no per-period topic: nothing is expected of them per period.
    health = rows.results['loop_health']['topics']['/controller/performance']
    assert health['count'] == n // 100 and health['expected'] is None


def test_performance_rows_without_a_column_are_refused_naming_it(tmp_path):
    columns = tuple(c for c in PERFORMANCE_COLUMNS if c != 'bound')
    _performance_bag(tmp_path / 'bag', 300, batch=100, columns=columns)
    with pytest.raises(AnalysisError, match='lack the column bound'):
        analyze_bag(tmp_path / 'bag')


@pytest.mark.parametrize('truth_as', ['rows', 'joint_states'])
def test_the_true_disturbance_is_paired_with_the_estimate_by_stamp(tmp_path, truth_as):
    # The plant's rows (plant/disturbance_true, since 2026-12-22) and the per-sample
    # JointState of older recordings give the same estimator errors, those of the arrays.
    n = 1200
    path = tmp_path / 'bag'
    t = np.arange(n) * PERIOD
    truth = np.column_stack([0.1 * np.sin(t), 0.2 * np.cos(3 * t)])
    estimate = truth + np.column_stack([0.01 * np.exp(-t), 0.02 * np.sin(7 * t)])
    names = ['fj_link', 'fj_motor']

    def write(writer, stamps):
        writer.add_topic('/disturbance_estimate', JOINT_STATE)
        for k in range(0, n, 2):  # every other state estimated: a stamp without a partner
            writer.write_message('/disturbance_estimate', joint_state(
                int(stamps[k]), names, [], [], estimate[k].tolist()), int(stamps[k]) + 400_000)
        if truth_as == 'rows':
            writer.add_topic('/plant/disturbance_true', FLOAT64_ARRAY)
            for k in range(0, n, 100):
                rows = [[stamps[i] * 1e-9, *truth[i]] for i in range(k, min(k + 100, n))]
                writer.write_message('/plant/disturbance_true',
                                     row_batch(rows, TRUTH_COLUMNS), int(stamps[k + 99]))
        else:
            writer.add_topic('/disturbance_true', JOINT_STATE)
            for k in range(n):
                writer.write_message('/disturbance_true', joint_state(
                    int(stamps[k]), names, [], [], truth[k].tolist()), int(stamps[k]) + 200_000)

    _performance_bag(path, n, batch=100, extra=write)
    got = analyze_bag(path).results['metrics']
    even = np.arange(0, n, 2)
    expected = estimator_metrics(t[even], (truth[even, 0], truth[even, 1]),
                                 (estimate[even, 0], estimate[even, 1]), 0.5)
    assert expected and set(expected) <= set(got)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-12), key
