"""
A lockstep run of the four nodes reproduces the offline closed loop, bit for bit.

``fj-run config/default.yaml --lockstep --duration 2`` starts plant, estimator, controller
and trajectory as separate processes (and, with ``--composed``, in one container process);
the test node records ``joint_states`` (stamped: the
measured state and the torque applied, so every output of every node in the loop) and the
controller's performance rows (each step's error).
Every one of the 1001 steps must equal :class:`fj_control.sim.offline.ClosedLoop` on the
same params file bit for bit (float64 over CDR is exact, and the nodes call the core in the
offline order with the same numbers). So every run repeats every other: the run of the
separate processes and the composed one are two runs of one deterministic function, and no
second run of each is made. The test's reader loses nothing: lockstep writers keep all samples
until every reliable reader has them (fj_control.ros.endpoints.publisher), so a reader that
falls behind slows the steps instead.
"""

from pathlib import Path
import sys

from node_harness import performance_rows, Process, Recorder, Ros, wait_until
import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from fj_control.config.schema import closed_loop
from fj_control.config.topics import PERFORMANCE_TOPIC

ROOT = Path(__file__).resolve().parents[1]
PARAMS = [str(ROOT / 'config' / 'default.yaml')]
DURATION = 1.0
RUN_TIMEOUT_S = 60.0


@pytest.fixture(scope='module')
def offline():
    return closed_loop(PARAMS).run(DURATION)


def lockstep_run(env, composed=False):
    """Run the graph once in lockstep; return the recorded arrays and fj-run's output."""
    ros = Ros('lockstep_recorder')
    try:
        # Subscribe to the performance rows first, and to joint_states (which the plant counts
        # before its first step: min_subscribers 3) only once the controller is matched
        # and the plant's publisher is known: the new reader then matches it at once,
        # before the plant sees it and starts, so that nothing of step 0 is missed.
        rec = Recorder(ros, {PERFORMANCE_TOPIC: Float64MultiArray})
        proc = Process([sys.executable, '-m', 'fj_control.tools.cli.run', *PARAMS, '--no-record',
                        '--lockstep', '--duration', str(DURATION),
                        '-p', 'plant.min_subscribers:=3',
                        # Matched on this side is not matched on the controller's: without
                        # this it may answer every step before its writer has this reader
                        # (seen: 0 of 1001 errors received, beside another test's graph).
                        '-p', 'controller.min_error_subscribers:=1',
                        *(['--composed'] if composed else [])], env)
        try:
            matched = wait_until(lambda: rec.matched(PERFORMANCE_TOPIC), 20.0)
            assert matched, f'the controller did not appear:\n{proc.output}'
            assert wait_until(lambda: ros.node.count_publishers('joint_states'), 20.0)
            rec.subscribe('joint_states', JointState)
            code = proc.wait(RUN_TIMEOUT_S)
            assert code == 0, f'fj-run exit {code}:\n{proc.output}'
        finally:
            proc.stop()
        n = int(round(DURATION * 1000)) + 1
        wait_until(lambda: performance_rows(rec.get(PERFORMANCE_TOPIC))['stamp'].size >= n, 2.0)
        rows = performance_rows(rec.get(PERFORMANCE_TOPIC))
        row_ns = np.round(rows['stamp'] * 1e9).astype(np.int64).tolist()
        assert row_ns == [k * 1_000_000 for k in range(n)], 'a step without its one row'
        js = rec.by_stamp('joint_states')
        stamps = sorted(js)
        missed = sorted({k * 1_000_000 for k in range(n)} - set(stamps))
        assert not missed, (f'the test reader missed {len(missed)} of {n} joint states '
                            f'(first at {missed[0] * 1e-9:g} s)\n{proc.output}')
        assert stamps == [k * 1_000_000 for k in range(n)], proc.output
        arrays = {
            'q': [js[s].position[0] for s in stamps],
            'theta': [js[s].position[1] for s in stamps],
            'q_rate': [js[s].velocity[0] for s in stamps],
            'theta_rate': [js[s].velocity[1] for s in stamps],
            'applied': [js[s].effort[1] for s in stamps],
            'spring': [js[s].effort[0] for s in stamps],
            'tracking_error': rows['error'],
        }
        return {k: np.array(v) for k, v in arrays.items()}, proc.output
    finally:
        ros.close()


def _steps_per_s(output):
    for line in output.splitlines():
        if 'steps/s' in line:
            return line.split('(')[1].split(' steps/s')[0]
    return '?'


@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_lockstep_equals_offline_bit_for_bit(ros_env, offline, composed):
    first, out1 = lockstep_run(ros_env, composed)
    s = offline.signals
    expected = {'q': s['measured_link_angle'], 'theta': s['measured_motor_angle'],
                'q_rate': s['measured_link_velocity'],
                'theta_rate': s['measured_motor_velocity'], 'applied': s['applied_torque'],
                'spring': s['spring_torque']}
    n = s['time'].size
    # y_d(t_k) is a pure function of t_k = k dt_ns 1e-9: the offline reference column.
    error = first['q'] - s['reference']
    offline_error = s['measured_link_angle'] - s['reference']
    worst = float(np.max(np.abs(error - offline_error)))
    te = first['tracking_error']
    assert te.size == n, f'{te.size} tracking_error messages for {n} steps'
    # The controller's own error (to the reference its law tracks: the blended one while a
    # start-up blend runs), against the offline loop's record of the same.
    worst_te = float(np.max(np.abs(te - s['error'])))
    print(f'\nlockstep vs offline over {n} steps: max |tracking error difference| '
          f'{worst:.3g} rad (from joint_states), {worst_te:.3g} rad (controller '
          f'tracking_error); {_steps_per_s(out1)} steps/s')
    assert worst == 0.0 and worst_te == 0.0
    for name, values in expected.items():
        np.testing.assert_array_equal(first[name], values, err_msg=name)
