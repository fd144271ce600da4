"""
fj-analyze against independent facts.

- A simulated bag's metrics equal ``fj-simulate --metrics`` of the same run. The simulator
  computes them from the true link angle, the bag carries the measured one (``tracking_error``
  = measured q - y_d); the shipped configs have no sensor noise or quantisation, so the two
  are the same floats, the times are k dt_ns in both, and the metrics agree to rounding
  (rtol 1e-12; in practice they are bit-identical).
- ``config/paper.yaml`` loses the bound at the time the simulator reports, and its time at
  the 100 N m limit is the number of clamped samples times 1 ms, counted on an in-process
  run of the same configuration.
- A simulated bag logs every message exactly 1 ms apart: 1000 Hz, no jitter, no gap, zero
  latency.
- A synthetic bag written with BagWriter has a known 11 ms gap, known per-command
  latencies, a known bound violation and known saturated samples: the loop-health figures
  must be exactly those.
- Missing, truncated and foreign bags and bags without the needed topics exit with 2 and one
  line naming the problem.
"""

from __future__ import annotations

import json
from pathlib import Path
import shutil
import subprocess
import sys

import numpy as np
from numpy.testing import assert_allclose
import pytest

from fj_control.bag import BagWriter, open_bag
from fj_control.config.topics import FLOAT64, float64, JOINT_STATE, joint_state
from fj_control.tools.analyze import analyze_bag, write_outputs
from fj_control.tools.analyze.cdr import decode_joint_states
from fj_control.tools.analyze.load import read_topics
from fj_control.tools.cli.analyze import main

REPO = Path(__file__).resolve().parents[1]
# The running interpreter's bin directory: the venv's, wherever FJ_VENV put it.
BIN = Path(sys.executable).parent
DURATION = '2'
RUNS = {
    'default': ['config/default.yaml'],
    'step': ['config/default.yaml', 'config/scenario_step.yaml'],
    'paper': ['config/paper.yaml'],
}


def _simulate(files: list[str], bag: Path, metrics: Path) -> None:
    subprocess.run([str(BIN / 'fj-simulate'), *files, '--duration', DURATION, '--bag',
                    str(bag), '--metrics', str(metrics), '--quiet'], cwd=REPO, check=True,
                   timeout=120)


@pytest.fixture(scope='module')
def sims(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """Bag and simulator metrics of each run (the step run as a bare .mcap file)."""
    root = tmp_path_factory.mktemp('sims')
    out = {}
    for name, files in RUNS.items():
        bag = root / (f'{name}.mcap' if name == 'step' else name)
        metrics = root / f'{name}.json'
        _simulate(files, bag, metrics)
        out[name] = (bag, json.loads(metrics.read_text()))
    return out


def _assert_same_metrics(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for key, value in want.items():
        if isinstance(value, float) and isinstance(got[key], float):
            assert_allclose(got[key], value, rtol=1e-12, atol=0, err_msg=key)
        else:
            assert got[key] == value, key


@pytest.mark.parametrize('name', list(RUNS))
def test_bag_metrics_equal_simulator_metrics(sims, name):
    bag, want = sims[name]
    a = analyze_bag(bag)
    _assert_same_metrics(a.results['metrics'], want)
    assert a.results['settings']['settling_time_source'].startswith('parameters/controller')
    assert a.results['prescribed_performance']['unpaired_samples'] == 0


def test_paper_parameters_lose_the_bound(sims):
    from fj_control.config.schema import closed_loop

    bag, want = sims['paper']
    r = analyze_bag(bag).results
    pp = r['prescribed_performance']
    assert pp['bound_held'] is False
    assert want['first_bound_exit_time'] is not None
    assert pp['first_bound_exit_time'] == pytest.approx(want['first_bound_exit_time'],
                                                        abs=1e-12)
    assert pp['bound_violation_samples'] == want['bound_violation_samples'] > 0
    assert pp['min_bound_margin'] < 0
    # Saturation, counted independently on an in-process run of the same configuration.
    run = closed_loop([REPO / 'config/paper.yaml']).run(float(DURATION))
    clamped = int(np.count_nonzero(np.abs(run['torque_command']) >= 100.0))
    effort = r['effort']
    assert effort['torque_limit'] == 100.0
    assert effort['saturated_samples'] == clamped > 0
    assert effort['saturation_time'] == pytest.approx(clamped * 1e-3, rel=1e-9)


def test_simulated_bag_loop_health_is_exact(sims):
    bag, _ = sims['default']
    lh = analyze_bag(bag).results['loop_health']
    assert lh['nominal_rate_hz'] == 1000.0
    # Every per-period topic of the simulated bag (fj_control.tools.recording), /clock too;
    # the performance and truth rows come in batches of telemetry_period = 0.1 s (100 steps).
    topics = dict(lh['topics'])
    for name in ('/controller/performance', '/plant/disturbance_true'):
        batches = topics.pop(name)
        assert batches['count'] == 21 and batches['expected'] is None
    assert len(topics) == 5
    for name, t in topics.items():
        assert t['count'] == t['expected'] == 2001, name
        assert t['missing'] == 0
        assert t['rate_hz'] == pytest.approx(1000.0, rel=1e-12)
        for key in ('period_min', 'period_p50', 'period_p99', 'period_max'):
            assert t[key] == pytest.approx(1e-3, rel=1e-12)
        assert t['jitter_max'] == 0.0
        assert t['gaps'] == 0 and t['longest_gap'] is None
    lat = lh['state_to_command_latency']
    assert lat['samples'] == 2001 and lat['unmatched'] == 0
    assert lat['latency_p50'] == lat['latency_p99'] == lat['latency_max'] == 0.0


def _no_fallback(*args, **kwargs):
    raise AssertionError('the chunk-index path fell back to BagReader.messages')


def test_fast_reader_equals_bag_reader(sims, synthetic, monkeypatch):
    from fj_control.tools.analyze import load

    with open_bag(synthetic[0]) as reader:
        assert reader.summary().chunk_count > 1
        with monkeypatch.context() as m:
            m.setattr(load, '_read_with_reader', _no_fallback)
            fast = read_topics(reader, list(reader.summary().topics))
        slow = read_topics(reader, list(reader.summary().topics), fast=False)
        for name in fast:
            assert np.array_equal(fast[name].log_ns, slow[name].log_ns)
            assert fast[name].data() == slow[name].data()
    bag, _ = sims['default']
    with open_bag(bag) as reader:
        names = list(reader.summary().topics)
        with monkeypatch.context() as m:
            m.setattr(load, '_read_with_reader', _no_fallback)
            fast = read_topics(reader, names)
        slow = read_topics(reader, names, fast=False)
        for name in names:
            assert np.array_equal(fast[name].log_ns, slow[name].log_ns)
            assert np.array_equal(fast[name].publish_ns, slow[name].publish_ns)
            assert fast[name].data() == slow[name].data()
        # The vectorised JointState decoder against mcap_ros2's.
        js = decode_joint_states(fast['/joint_states'], ('fj_link', 'fj_motor'))
        decoded = [m.message for m in reader.messages(['/joint_states'])]
    assert np.array_equal(js.position, [m.position for m in decoded])
    assert np.array_equal(js.velocity, [m.velocity for m in decoded])
    assert np.array_equal(js.effort, [m.effort for m in decoded])
    assert np.array_equal(js.stamp_ns, [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                                        for m in decoded])


# -- a synthetic bag with known timing -----------------------------------------------------

MS = 1_000_000
N = 1001
GAP = range(500, 510)       # joint_states missing here: one 11 ms period (499 -> 510 ms)
VIOLATION = 700             # |e| > rho at this controller sample
SATURATED = range(100, 150)  # tau at the 10 N m limit


def _latency_ns(k: int) -> int:
    return 700_000 if k % 100 == 0 else 200_000


def _write_synthetic(path: Path, *, parameters: bool = True) -> dict:
    """Joint states every 1 ms but for GAP; controller outputs every 1 ms, a latency later."""
    state_ns = np.array([k * MS for k in range(N) if k not in GAP])
    command_ns = np.array([k * MS + _latency_ns(k) for k in range(N)])
    with BagWriter(path, chunk_size=16 * 1024) as w:
        for topic, type_name in (('/joint_states', JOINT_STATE), ('/tracking_error', FLOAT64),
                                 ('/performance_bound', FLOAT64),
                                 ('/torque_command', FLOAT64), ('/rosout_like', FLOAT64)):
            w.add_topic(topic, type_name)
        if parameters:
            w.add_metadata('parameters/controller', {
                'rate_hz': '1000.0', 'torque_limit': '10.0',
                'performance.settling_time': '0.25', 'link_joint': '"fj_link"',
                'motor_joint': '"fj_motor"'})
        events = [(int(t), 0, k) for k, t in enumerate(state_ns)]
        events += [(int(t), 1, k) for k, t in enumerate(command_ns)]
        for t, kind, k in sorted(events):
            if kind == 0:
                # Motor first: the analyser must map joints by name.
                q = float(state_ns[k]) * 1e-9
                w.write_message('/joint_states', joint_state(
                    t, ['fj_motor', 'fj_link'], [2.0 * q, q], [0.0, 0.0], [0.0, 0.0]), t)
            else:
                e = 0.06 if k == VIOLATION else 0.01
                tau = 10.0 if k in SATURATED else 1.0
                w.write_message('/tracking_error', float64(e), t)
                w.write_message('/performance_bound', float64(0.05), t)
                w.write_message('/torque_command', float64(tau), t)
        for k in range(0, N, 100):
            w.write_message('/rosout_like', float64(0.0), k * MS)
    return {'state_ns': state_ns, 'command_ns': command_ns}


@pytest.fixture(scope='module')
def synthetic(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp('synthetic') / 'synthetic'
    return path, _write_synthetic(path)


def test_synthetic_loop_health(synthetic):
    path, known = synthetic
    a = analyze_bag(path)
    r = a.results
    assert r['topics']['joint_states'] == '/joint_states'
    lh = r['loop_health']
    js = lh['topics']['/joint_states']
    assert js['count'] == N - len(GAP)
    assert js['gaps'] == 1
    assert js['longest_gap'] == pytest.approx(0.011, abs=1e-15)
    assert js['gap_time'] == pytest.approx(0.010, abs=1e-15)
    assert js['rate_hz'] == pytest.approx((js['count'] - 1) / 1.0, rel=1e-12)
    # Recording from 0 to 1000.7 ms: 1001 messages expected at 1 kHz.
    assert js['expected'] == N and js['missing'] == len(GAP)
    tc = lh['topics']['/torque_command']
    assert tc['count'] == tc['expected'] == N and tc['gaps'] == 0
    assert tc['period_min'] == pytest.approx(0.5e-3, abs=1e-15)
    assert tc['period_max'] == pytest.approx(1.5e-3, abs=1e-15)
    assert tc['jitter_max'] == pytest.approx(0.5e-3, abs=1e-15)
    other = lh['topics']['/rosout_like']
    assert other['contract_topic'] is None and other['expected'] is None
    assert other['period_p50'] == pytest.approx(0.1, abs=1e-15)
    # Latency: each command minus the last state at or before it (10.2 ms at the gap's end).
    state, cmd = known['state_ns'], known['command_ns']
    latency = np.array([c - state[state <= c].max() for c in cmd]) * 1e-9
    lat = lh['state_to_command_latency']
    assert lat['samples'] == N and lat['unmatched'] == 0
    assert lat['latency_p50'] == pytest.approx(0.2e-3, abs=1e-15)
    assert lat['latency_max'] == pytest.approx(10.2e-3, abs=1e-15)
    assert lat['latency_p99'] == pytest.approx(np.percentile(latency, 99), abs=1e-15)
    assert set(lh['absent_topics']) >= {'reference', 'plant/disturbance_true'}


def test_synthetic_metrics_and_time_base(synthetic):
    path, known = synthetic
    a = analyze_bag(path)
    r = a.results
    t0 = known['command_ns'][0]
    pp = r['prescribed_performance']
    assert pp['bound_held'] is False
    assert pp['bound_violation_samples'] == 1
    assert pp['first_bound_exit_time'] == pytest.approx(
        (known['command_ns'][VIOLATION] - t0) * 1e-9, abs=1e-15)
    assert pp['min_bound_margin'] == pytest.approx(-0.01, abs=1e-15)
    assert r['settings']['settling_time'] == 0.25
    ef = r['effort']
    assert ef['torque_limit'] == 10.0
    assert ef['saturated_samples'] == len(SATURATED)
    start, stop = known['command_ns'][SATURATED.start], known['command_ns'][SATURATED.stop]
    assert ef['saturation_time'] == pytest.approx((stop - start) * 1e-9, abs=1e-12)
    assert ef['first_saturation_time'] == pytest.approx((start - t0) * 1e-9, abs=1e-15)
    # Joints mapped by name although the motor comes first in each message.
    assert_allclose(a.series['link_position'], known['state_ns'] * 1e-9, rtol=1e-15)
    assert_allclose(a.series['motor_position'], 2e-9 * known['state_ns'], rtol=1e-15)
    assert 'estimator_rms_error_link' not in r['metrics']
    # The reader path (BagReader.messages) gives the same analysis as the chunk-index path.
    assert analyze_bag(path, fast=False).results == r


def test_defaults_without_parameter_metadata(tmp_path):
    path = tmp_path / 'bare'
    _write_synthetic(path, parameters=False)
    r = analyze_bag(path).results
    assert r['settings']['settling_time'] == 0.5
    assert r['settings']['torque_limit'] is None and r['effort']['saturation_time'] is None
    assert r['settings']['rate_hz'] == pytest.approx(1000.0)
    assert any('T1 = 0.5 s assumed' in n for n in r['notes'])
    overridden = analyze_bag(path, settling_time=0.1, torque_limit=10.0).results
    assert overridden['settings']['settling_time'] == 0.1
    assert overridden['effort']['saturated_samples'] == len(SATURATED)


def test_variable_layout_joint_states_decode(tmp_path):
    """Messages whose joint lists differ take the per-message path; compare with mcap_ros2."""
    path = tmp_path / 'mixed'
    with BagWriter(path) as w:
        w.add_topic('joint_states', JOINT_STATE)
        for k in range(50):
            names = ['fj_link', 'fj_motor'] + (['extra_joint'] if k % 3 == 0 else [])
            w.write_message('joint_states', joint_state(
                k * MS, names, [0.1 * k + i for i in range(len(names))],
                [] if k % 2 else [1.0] * len(names), [float(-k)] * len(names)), k * MS)
    with open_bag(path) as reader:
        raw = read_topics(reader, ['joint_states'])['joint_states']
        assert raw.rows is None
        js = decode_joint_states(raw, ('fj_link', 'fj_motor'))
        decoded = [m.message for m in reader.messages(['joint_states'])]
    assert np.array_equal(js.position, [m.position[:2] for m in decoded])
    assert np.array_equal(js.effort, [m.effort[:2] for m in decoded])
    assert np.isnan(js.velocity[1::2]).all() and (js.velocity[::2] == 1.0).all()


# -- outputs and the command line ----------------------------------------------------------

def test_comparison_of_two_bags(sims, tmp_path):
    a = analyze_bag(sims['default'][0], label='M1 default')
    b = analyze_bag(sims['paper'][0], label='paper')
    paths = write_outputs([a, b], tmp_path)
    doc = json.loads(paths['json'].read_text())
    assert [x['label'] for x in doc['bags']] == ['M1 default', 'paper']
    table = doc['comparison']
    assert table['labels'] == ['M1 default', 'paper']
    held = next(row for row in table['rows'] if row['key'] == 'prescribed_performance.bound_held')
    assert held['values'] == [True, False]
    report = paths['report'].read_text()
    assert '| metric | M1 default | paper |' in report
    assert '| bound held | yes | no |' in report
    for name in ('compare_error.png', 'compare_tracking.png', 'compare_torque.png',
                 'M1_default_error.png', 'paper_timing.png', 'paper_disturbance.png'):
        assert (tmp_path / name).stat().st_size > 1000, name


def test_cli_function_call(sims, tmp_path, capsys):
    out = tmp_path / 'out'
    assert main([str(sims['step'][0]), '--out', str(out), '--no-plots', '--quiet']) == 0
    doc = json.loads((out / 'analysis.json').read_text())
    assert doc['bags'][0]['label'] == 'step' and doc['comparison'] is None
    _assert_same_metrics(doc['bags'][0]['metrics'], sims['step'][1])
    assert (out / 'report.md').read_text().startswith('# fj-analyze report')
    assert main([str(sims['step'][0]), '--label', 'a', 'b', '--out', str(out)]) == 2
    assert 'one --label per bag' in capsys.readouterr().err


def test_cli_subprocess_two_bags(sims, tmp_path):
    out = tmp_path / 'cmp'
    proc = subprocess.run([str(BIN / 'fj-analyze'), str(sims['default'][0]),
                           str(sims['step'][0]), '--label', 'sine', 'step', '--out', str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / 'analysis.json').read_text())
    assert doc['comparison']['labels'] == ['sine', 'step']
    assert (out / 'compare_error.png').is_file() and (out / 'sine_error.png').is_file()
    assert 'report.md' in proc.stdout


def _cli_error(capsys, *argv: str) -> str:
    assert main([*argv, '--quiet', '--no-plots']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'Traceback' not in err
    assert err.startswith('fj-analyze: ')
    return err


def test_error_missing_bag(capsys, tmp_path):
    err = _cli_error(capsys, str(tmp_path / 'nope'), '--out', str(tmp_path / 'o'))
    assert 'no bag at' in err and 'nope' in err


def test_error_foreign_file(capsys, tmp_path):
    foreign = tmp_path / 'notes.mcap'
    foreign.write_text('these are not the bytes you are looking for\n')
    err = _cli_error(capsys, str(foreign), '--out', str(tmp_path / 'o'))
    assert 'not an MCAP file' in err


def test_error_truncated_bag(sims, capsys, tmp_path):
    src, _ = sims['default']
    bag = tmp_path / 'cut'
    shutil.copytree(src, bag)
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    err = _cli_error(capsys, str(bag), '--out', str(tmp_path / 'o'))
    assert f'fj-bag repair {bag}' in err and 'truncated' in err
    # The same from a real process: one line, no traceback.
    proc = subprocess.run([str(BIN / 'fj-analyze'), str(mcap), '--out', str(tmp_path / 'p')],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count('\n') == 1 and f'fj-bag repair {mcap}' in proc.stderr


def test_error_missing_topics(capsys, tmp_path):
    path = tmp_path / 'states_only'
    with BagWriter(path) as w:
        w.add_topic('/joint_states', JOINT_STATE)
        w.add_topic('/tracking_error', FLOAT64)
        w.write_message('/joint_states', joint_state(0, ['a'], [0.0], [0.0], [0.0]), 0)
    err = _cli_error(capsys, str(path), '--out', str(tmp_path / 'o'))
    assert 'tracking_error, performance_bound, torque_command' in err
    assert '/joint_states' in err  # what the bag does have


def test_topic_and_parameter_resolution_with_namespaces():
    from fj_control.tools.analyze import AnalysisError, resolve_topics
    from fj_control.tools.analyze.compute import node_record

    assert resolve_topics(['joint_states', '/clock'])['joint_states'] == 'joint_states'
    assert resolve_topics(['/joint_states'])['joint_states'] == '/joint_states'
    assert resolve_topics(['/r1/joint_states'])['joint_states'] == '/r1/joint_states'
    names = ['/r1/joint_states', '/r2/joint_states', '/clock']
    with pytest.raises(AnalysisError, match='--namespace'):
        resolve_topics(names)
    assert resolve_topics(names, '/r2')['joint_states'] == '/r2/joint_states'
    assert resolve_topics(names, 'r2')['/clock'] == '/clock'
    records = {'parameters/r1/controller': {'torque_limit': '5.0'},
               'parameters/r2/controller': {'torque_limit': '7.0'},
               'parameters/recorder': {}}
    assert node_record(records, 'controller') == (None, {})
    assert node_record(records, 'controller', '/r2') == ('parameters/r2/controller',
                                                         {'torque_limit': 7.0})
    assert node_record({'parameters/r1/controller': {'k1': '2.0'}}, 'controller')[1] == \
        {'k1': 2.0}
