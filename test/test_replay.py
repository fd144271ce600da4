"""
``fj-replay`` on a bag written by ``fj-simulate``: playback into ROS, and the offline re-run.

Playback: a subscriber in this process must receive exactly the stored bytes of every
message of the selected topics, in order, sent at the recorded timing divided by the rate
(checked on the publisher's send timestamps, so the subscriber's own lag does not count).
Re-run: the simulated bag holds the estimator's and the controller's outputs of the same
discrete-time loop, so a fresh estimator configured by the same params files reproduces
them (differences at rounding level), and a changed filter constant does not.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.bag import open_bag
from fj_control.tools.cli import replay

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'default.yaml'
BIN = Path(sys.executable).parent
DURATION_S = 1.0
RATE = 2.0
PLAYED = ('joint_states', 'torque_command')


def _command(name, module):
    exe = BIN / name
    return [str(exe)] if exe.exists() else [sys.executable, '-m', module]


def _env(ros_env):
    env = dict(ros_env)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO), env.get('PYTHONPATH')]))
    return env


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory, ros_env):
    """Simulate 1 s of the default configuration into a bag, as fj-simulate writes it."""
    bag = tmp_path_factory.mktemp('sim') / 'run'
    done = subprocess.run([*_command('fj-simulate', 'fj_control.tools.cli.simulate'), str(CONFIG),
                           '--duration', str(DURATION_S), '--bag', str(bag), '--quiet'],
                          capture_output=True, text=True, env=_env(ros_env), timeout=120,
                          check=False)
    assert done.returncode == 0, done.stderr
    return bag


@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


class _Listener:
    """Raw subscriptions that keep (send time, bytes) of every message, spun in a thread."""

    def __init__(self, topics):
        self.node = rclpy.create_node('fj_replay_listener')
        self.received = {name: [] for name in topics}
        for name, msg_type in topics.items():
            # Deep enough for the whole replay: a slow listener must not lose anything.
            self.node.create_subscription(msg_type, name, self._callback(name),
                                          QoSProfile(depth=5000), raw=True)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _callback(self, name):
        def on_message(data, info):
            self.received[name].append((info['source_timestamp'], data))
        return on_message

    def wait_for(self, counts, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(len(self.received[k]) >= n for k, n in counts.items()):
                return
            time.sleep(0.05)

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=2.0)
        self.node.destroy_node()


def test_play_republishes_stored_bytes_at_recorded_timing(sim_bag, ros, ros_env):
    with open_bag(sim_bag) as bag:
        stored = {name: [(m.log_time_ns, m.data)
                         for m in bag.messages(replay.bag_topic(bag.summary().topics, name),
                                               decode=False)]
                  for name in PLAYED}
        start_ns, end_ns = bag.summary().start_ns, bag.summary().end_ns
    listener = _Listener({'joint_states': JointState, 'torque_command': Float64,
                          '/clock': Clock})
    try:
        done = subprocess.run(
            [*_command('fj-replay', 'fj_control.tools.cli.replay'), str(sim_bag),
             '--rate', str(RATE),
             '--topics', *PLAYED, '--clock', '50', '--wait-for-subscribers', '30',
             '--delay', '0.5', '--realtime'],
            capture_output=True, text=True, env=_env(ros_env), timeout=120, check=False)
        assert done.returncode == 0, done.stderr
        listener.wait_for({name: len(stored[name]) for name in PLAYED}, 10.0)
    finally:
        listener.close()
    assert 'published 2002 messages (/joint_states 1001, /torque_command 1001)' in done.stdout
    for name in PLAYED:
        got = listener.received[name]
        assert len(got) == len(stored[name]) == 1001, name
        assert [data for _, data in got] == [data for _, data in stored[name]], name
        # Sent at (log time - first log time) / rate after the first, within 50 ms (a loaded
        # 2-core machine: --realtime, or the real-time graph tests on the other worker
        # delayed an ordinary player by 52.5 ms once); the whole run within 10 %.
        sent0, log0 = got[0][0], stored[name][0][0]
        offsets = [abs((sent - sent0) - (log - log0) / RATE) * 1e-9
                   for (sent, _), (log, _) in zip(got, stored[name])]
        assert max(offsets) < 0.05, (name, max(offsets))
        span = (got[-1][0] - sent0) * 1e-9
        assert abs(span - DURATION_S / RATE) < 0.1 * DURATION_S / RATE, span
    clock = [deserialize_message(data, Clock).clock for _, data in listener.received['/clock']]
    times = [c.sec * 1_000_000_000 + c.nanosec for c in clock]
    assert len(times) >= 10  # 50 Hz for 0.5 s
    assert times == sorted(times)
    assert start_ns <= times[0] and times[-1] <= end_ns + 1e9 / 50 * RATE


def test_rerun_same_config_reproduces_estimates_and_torques(sim_bag):
    result = replay.rerun(sim_bag, [CONFIG], controller=True)
    assert result.joint_states == len(result.estimates) == 1001
    assert result.unmatched_recorded == result.unmatched_rerun == 0
    for name in replay.ESTIMATE_CHANNELS:
        diff = result.estimator[name]
        assert diff.count == 1001
        assert diff.max_abs <= 1e-12, (name, diff)  # same arithmetic, same inputs
        assert diff.recorded_rms > 0.1  # and the comparison is not trivially of zeros
    torque = result.controller['torque']
    assert torque.count == 1001
    assert torque.max_abs <= 1e-9 * max(1.0, torque.recorded_rms), torque


def test_rerun_changed_filter_constant_differs(sim_bag):
    result = replay.rerun(sim_bag, [CONFIG], ['estimator.filter_constant:=0.02'])
    assert result.groups['estimator']['estimator'].filter_constant == 0.02
    # k enters Eq.(14) as I_m / k and J_m / k: a doubled k changes the estimates visibly.
    assert result.estimator['delta1_hat'].max_abs > 1e-3
    assert result.estimator['delta2_hat'].max_abs > 1e-2
    status = replay.main(['--rerun-estimator', str(CONFIG), '-p',
                          'estimator.filter_constant:=0.02', '--expect-match', '1e-9',
                          str(sim_bag)])
    assert status == 1


def test_rerun_cli_writes_new_bag_with_rerun_estimates(sim_bag, tmp_path, ros_env):
    out = tmp_path / 'rerun'
    done = subprocess.run(
        [*_command('fj-replay', 'fj_control.tools.cli.replay'), '--rerun-estimator', str(CONFIG),
         '--rerun-controller', str(sim_bag), '--out', str(out), '--expect-match', '1e-9'],
        capture_output=True, text=True, env=_env(ros_env), timeout=120, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'delta1_hat       1001' in done.stdout
    with open_bag(sim_bag) as src, open_bag(out) as new:
        src_counts = {t.name: t.message_count for t in src.summary().topics.values()}
        new_counts = {t.name: t.message_count for t in new.summary().topics.values()}
        recorded = [list(m.message.effort) for m in src.messages('/disturbance_estimate')]
        rerun = [list(m.message.effort)
                 for m in new.messages('/disturbance_estimate_rerun')]  # next to the input
        stamps = [m.publish_time_ns for m in new.messages('/disturbance_estimate_rerun',
                                                          decode=False)]
        joint_stamps = [m.publish_time_ns for m in src.messages('/joint_states',
                                                                decode=False)]
        records = {m.name: m.data for m in new.metadata()}
    assert new_counts == {**src_counts, '/disturbance_estimate_rerun': 1001,
                          '/torque_command_rerun': 1001}
    assert len(rerun) == len(recorded) == 1001
    assert max(abs(a - b) for r, q in zip(rerun, recorded) for a, b in zip(r, q)) <= 1e-12
    assert stamps == joint_stamps
    assert 'rerun' in records and 'rerun/parameters/estimator' in records
    assert records['fj']['source'] == 'fj-simulate'  # the source's records are kept


def test_play_loop_from_start_offset_until_sigint(sim_bag, ros, ros_env):
    with open_bag(sim_bag) as bag:
        start_ns = bag.summary().start_ns
    listener = _Listener({'joint_states': JointState})
    proc = subprocess.Popen(
        [*_command('fj-replay', 'fj_control.tools.cli.replay'), str(sim_bag), '--topics',
         'joint_states', '--start-offset', '0.8', '--rate', '2', '--loop',
         '--wait-for-subscribers', '30', '--delay', '0.3'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(ros_env))
    try:
        listener.wait_for({'joint_states': 3 * 201}, 30.0)  # three passes of 0.2 s of bag
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == 0, err
    assert 'stopped by SIGINT' in out
    stamps = [deserialize_message(data, JointState).header.stamp
              for _, data in listener.received['joint_states']]
    ns = [s.sec * 1_000_000_000 + s.nanosec for s in stamps]
    assert min(ns) == start_ns + 800_000_000  # every pass starts at the offset
    assert ns.count(min(ns)) >= 3  # and starts again after the last message


def test_rerun_and_bag_tools_need_no_ros(sim_bag):
    probe = textwrap.dedent(f"""
        import importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == 'rclpy' or name.startswith('rclpy.'):
                    raise ModuleNotFoundError(name)

        sys.meta_path.insert(0, Block())
        from fj_control.tools.cli import bag, replay
        import fj_control.config.recording_params
        result = replay.rerun({str(sim_bag)!r}, [{str(CONFIG)!r}])
        assert result.estimator['delta1_hat'].max_abs == 0.0
        assert bag.main(['check', {str(sim_bag)!r}]) == 0
        print('ok')
    """)
    done = subprocess.run([sys.executable, '-c', probe], capture_output=True, text=True,
                          timeout=120, check=False, cwd=REPO)
    assert done.returncode == 0 and done.stdout.strip().endswith('ok'), done.stderr
