"""
The recorder node as a process: what it writes, what a crash costs, how it refuses to start.

A publisher process sends known JointState and Float64 messages at 1 kHz; the recorder
(``python -m fj_control.bag.recorder_node``) records them. The bag is read back with two
independent readers, ``rosbags`` (its own MCAP parser and CDR decoder) and ``mcap`` (raw
records and summary), and compared with what was published: every message, in order, with
log time = receive time (non-decreasing) and publish time = ``header.stamp``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import select
import signal
import struct
import subprocess
import sys
import textwrap
import time

from mcap.reader import make_reader
import pytest
from rosbags.highlevel import AnyReader
import yaml

import fj_control
from fj_control.bag import open_bag, read_metadata_yaml, repair, TruncatedBagError

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 1000.0
RUN_S = 2.0
FLUSH_INTERVAL_S = 0.5
STAMP0_NS = 1_000_000_000_000  # header.stamp of message i: 1000 s + i ms

PUBLISHER = textwrap.dedent("""
    import json, sys, threading, time
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    rate, duration, linger = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    sim_clock = sys.argv[4] == 'clock'  # publish /clock = the stamp before each message
    # History: 10, or the graph's own publisher QoS ('contract', fj_control.ros.endpoints).
    history = sys.argv[5] if len(sys.argv) > 5 else '10'
    if history == 'contract':
        from fj_control.ros.endpoints import qos
        js_qos, tc_qos = qos('joint_states'), qos('torque_command')
    else:
        js_qos = tc_qos = int(history)
    rclpy.init()
    node = rclpy.create_node('fj_test_publisher')
    node.declare_parameter('answer', 42)
    js = node.create_publisher(JointState, 'joint_states', js_qos)
    tc = node.create_publisher(Float64, 'torque_command', tc_qos)
    if sim_clock:
        from rosgraph_msgs.msg import Clock
        clock = node.create_publisher(Clock, '/clock', 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()  # answers parameter queries
    deadline = time.monotonic() + 60
    while js.get_subscription_count() == 0 or tc.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print(json.dumps({'error': 'no subscriber'}), flush=True)
            sys.exit(3)
        time.sleep(0.02)
    time.sleep(0.5)  # let both ends of the reliable match settle
    t0 = time.monotonic()
    print(json.dumps({'start': t0}), flush=True)
    i = 0
    while True:
        now = time.monotonic()
        if now - t0 >= duration:
            break
        target = t0 + i / rate
        if now < target:
            time.sleep(target - now)
            continue
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(1_000_000_000_000 + i * 1_000_000,
                                                            1_000_000_000)
        if sim_clock:
            c = Clock()
            c.clock = m.header.stamp
            clock.publish(c)
        m.name = ['fj_link', 'fj_motor']
        m.position = [i * 1e-3, -i * 1e-3]
        m.velocity = [float(i), 2.0 * i]
        m.effort = [0.5 * i, 0.25]
        js.publish(m)
        tc.publish(Float64(data=0.5 * i))
        i += 1
    print(json.dumps({'published': i, 'end': time.monotonic()}), flush=True)
    js.wait_for_all_acked(Duration(seconds=2))
    tc.wait_for_all_acked(Duration(seconds=2))
    time.sleep(linger)
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown()
""")


def _env(ros_env):
    env = dict(ros_env)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO), env.get('PYTHONPATH')]))
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _recorder(env, params_file, *extra):
    return subprocess.Popen(
        [sys.executable, '-m', 'fj_control.bag.recorder_node', '--ros-args',
         '--params-file', str(params_file), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=REPO)


def _publisher(env, duration=RUN_S, linger=1.0, clock=False, history='10'):
    return subprocess.Popen([sys.executable, '-c', PUBLISHER, str(RATE_HZ), str(duration),
                             str(linger), 'clock' if clock else 'wall', history],
                            stdout=subprocess.PIPE, text=True, env=env)


def _read_json(proc, timeout_s):
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, 'publisher did not report in time'
    line = proc.stdout.readline()
    assert line, 'publisher exited early'
    doc = json.loads(line)
    assert 'error' not in doc, doc
    return doc


def _params_file(tmp_path, bag_dir):
    path = tmp_path / 'recorder.yaml'
    path.write_text(yaml.safe_dump({'recorder': {'ros__parameters': {
        'output': str(bag_dir), 'topics': ['joint_states', 'torque_command'],
        'flush_interval': FLUSH_INTERVAL_S, 'discovery_timeout': 5.0,
        'params_files': [str(path)]}}}))
    return path


def _stop(proc, sig, timeout=30):
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=timeout)
    return out


def _record(env, tmp, bag_dir, during=None, **publisher_args):
    """
    Record the test publisher until it ends, then stop the recorder with SIGINT.

    ``during(recorder, start)`` runs once the publisher has started publishing (``start``: its
    monotonic time). Return (messages published per topic, the recorder's output); the
    recorder must have exited with 0.
    """
    publisher = _publisher(env, **publisher_args)
    recorder = _recorder(env, _params_file(tmp, bag_dir))
    try:
        start = _read_json(publisher, 60)['start']
        if during is not None:
            during(recorder, start)
        published = _read_json(publisher, 30)['published']
        publisher.wait(timeout=30)
        log = _stop(recorder, signal.SIGINT)
    finally:
        for proc in (publisher, recorder):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)  # a stopped one must run to die
                proc.kill()
    assert recorder.returncode == 0, log
    return published, log


def _expected_joint_state(i):
    return ([i * 1e-3, -i * 1e-3], [float(i), 2.0 * i], [0.5 * i, 0.25])


@pytest.fixture(scope='module')
def recording(tmp_path_factory, ros_env):
    """Record 2 s of the test publisher, stop with SIGINT; return bag, published count, log."""
    tmp = tmp_path_factory.mktemp('recording')
    bag_dir = tmp / 'bag'
    published, log = _record(_env(ros_env), tmp, bag_dir)
    return bag_dir, published, log


def test_sigint_finishes_bag_and_logs_counts(recording):
    bag_dir, published, log = recording
    assert published > 0.9 * RATE_HZ * RUN_S
    assert (f'/joint_states {published}, /torque_command {published}; no loss detected'
            in log), log
    meta = read_metadata_yaml(bag_dir)
    assert meta['message_count'] == 2 * published
    assert {t['topic_metadata']['name']: t['message_count']
            for t in meta['topics_with_message_count']} == {'/joint_states': published,
                                                            '/torque_command': published}


def test_rosbags_reads_every_published_message(recording):
    bag_dir, published, _ = recording
    with AnyReader([bag_dir]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        # Resolved names, as ros2 bag record writes them (the recorder runs at the root).
        assert types == {'/joint_states': 'sensor_msgs/msg/JointState',
                         '/torque_command': 'std_msgs/msg/Float64'}
        joints, torques = [], []
        for conn, log_time, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            (joints if conn.topic == '/joint_states' else torques).append((log_time, msg))
    assert len(joints) == len(torques) == published  # zero loss
    for i, (_, msg) in enumerate(joints):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert stamp == STAMP0_NS + i * 1_000_000
        assert list(msg.name) == ['fj_link', 'fj_motor']
        position, velocity, effort = _expected_joint_state(i)
        assert msg.position.tolist() == position
        assert msg.velocity.tolist() == velocity
        assert msg.effort.tolist() == effort
    assert [msg.data for _, msg in torques] == [0.5 * i for i in range(published)]


def test_mcap_summary_schemas_chunks_qos_and_times(recording):
    bag_dir, published, _ = recording
    mcap_path = next(bag_dir.glob('*.mcap'))
    with open(mcap_path, 'rb') as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        stats = summary.statistics
        assert stats.message_count == 2 * published
        assert sorted(stats.channel_message_counts.values()) == [published, published]
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {
            'zstd'}
        # Time-bounded chunks: about one per flush interval (the run lasts RUN_S).
        assert len(summary.chunk_indexes) >= RUN_S / FLUSH_INTERVAL_S - 1
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {'sensor_msgs/msg/JointState', 'std_msgs/msg/Float64'}
        assert all(s.encoding == 'ros2msg' for s in schemas.values())
        assert 'MSG: std_msgs/Header' in schemas['sensor_msgs/msg/JointState'].data.decode()
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr'
            offered = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            assert isinstance(offered, list) and len(offered) == 1  # one publisher
            assert offered[0]['reliability'] == 'reliable'
            assert offered[0]['durability'] == 'volatile'
            assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        topics = {c.id: c.topic for c in summary.channels.values()}
        previous = 0
        sequences = {name: [] for name in topics.values()}
        for _, channel, message in reader.iter_messages(log_time_order=False):  # file order
            assert message.log_time >= previous  # receive time, never decreasing
            previous = message.log_time
            sequences[channel.topic].append(message.sequence)
            if channel.topic == '/joint_states':
                i = len(sequences['/joint_states']) - 1
                assert message.publish_time == STAMP0_NS + i * 1_000_000  # header.stamp
            else:
                assert message.publish_time == message.log_time  # Float64 has no stamp
    assert all(seq == list(range(1, published + 1)) for seq in sequences.values())
    # Receive times span the publishing time (1 kHz for RUN_S), give or take scheduling.
    assert abs((stats.message_end_time - stats.message_start_time) * 1e-9 - RUN_S) < 0.3


def test_metadata_records_describe_the_run(recording):
    bag_dir, published, _ = recording
    with open_bag(bag_dir) as bag:
        records = {m.name: m.data for m in bag.metadata()}
        attachments = {a.name: a for a in bag.attachments()}
    fj = records['fj']
    assert fj['package_version'] == fj_control.__version__
    assert fj['clock_mode'] == 'wall' and fj['use_sim_time'] == 'false'
    assert json.loads(fj['topics']) == ['/joint_states', '/torque_command']
    own = records['parameters/recorder']
    assert json.loads(own['flush_interval']) == FLUSH_INTERVAL_S
    assert json.loads(own['queue_depth']) == 1000
    assert json.loads(records['parameters/fj_test_publisher']['answer']) == 42
    done = records['recording']
    assert json.loads(done['received']) == {'/joint_states': published,
                                            '/torque_command': published}
    assert json.loads(done['written']) == json.loads(done['received'])
    zeros = {'/joint_states': 0, '/torque_command': 0}
    assert json.loads(done['publication_gaps']) == zeros
    assert json.loads(done['incompatible_qos_publishers']) == zeros
    assert done['stop_reason'] == 'SIGINT' and done['error'] == ''
    assert '/fj_test_publisher' in json.loads(done['parameters_obtained'])
    assert 'recorder:' in attachments['recorder.yaml'].data.decode()
    meta = read_metadata_yaml(bag_dir)
    assert meta['custom_data']['fj.clock_mode'] == 'wall'


def test_sigkill_loses_at_most_about_a_second(tmp_path, ros_env):
    bag_dir = tmp_path / 'killed'
    env = _env(ros_env)
    publisher = _publisher(env, duration=RUN_S, linger=0.0)
    recorder = _recorder(env, _params_file(tmp_path, bag_dir))
    try:
        start = _read_json(publisher, 60)['start']
        time.sleep(max(0.0, start + 1.5 - time.monotonic()))
        killed_at = time.monotonic()
        _stop(recorder, signal.SIGKILL)
        publisher.kill()  # its remaining output is not needed
        publisher.communicate(timeout=30)
    finally:
        for proc in (publisher, recorder):
            if proc.poll() is None:
                proc.kill()
    assert recorder.returncode == -signal.SIGKILL
    sent = int((killed_at - start) * RATE_HZ)  # per topic, published before the kill
    with pytest.raises(TruncatedBagError):
        open_bag(bag_dir)
    result = repair(bag_dir)
    assert result.was_truncated and result.bad_chunks == 0 and result.orphan_messages == 0
    for topic in ('/joint_states', '/torque_command'):
        lost = sent - result.messages[topic]
        # flush_interval 0.5 s bounds what sits in memory; 1 s allows for scheduling slack.
        assert -50 <= lost <= RATE_HZ * 1.0, (topic, sent, result.messages)
    print(f'SIGKILL after {sent} messages per topic: recovered {result.messages}')
    with AnyReader([bag_dir]) as reader:  # complete again for an independent reader
        assert sum(1 for _ in reader.messages()) == result.message_count
    with open_bag(bag_dir) as bag:
        records = [m.name for m in bag.metadata()]
        joints = list(bag.messages('/joint_states'))
    assert 'fj' in records and 'parameters/recorder' in records  # written at start, synced
    assert 'recording' not in records  # the end record died with the process
    # What survived is the first messages, contiguous and intact.
    assert [m.publish_time_ns for m in joints] == [STAMP0_NS + i * 1_000_000
                                                   for i in range(len(joints))]
    assert joints[-1].message.position == _expected_joint_state(len(joints) - 1)[0]


#: How long the stalled recorder is stopped: 500 samples per topic at 1 kHz, half the
#: graph's publisher history (WRITER_HISTORY), and far more than the recorder's UDP socket
#: buffer holds (the kernel's default 212,992 bytes, charged at about 1 KB per small
#: datagram: a few hundred of the 1,000 datagrams the stall leaves unread).
STALL_S = 0.5


def _socket_buffer_bytes():
    """Return the kernel's default UDP receive buffer, bytes (the recorder's DDS sockets')."""
    try:
        return int(Path('/proc/sys/net/core/rmem_default').read_text())
    except (OSError, ValueError):
        return None


@pytest.mark.parametrize('history', ['contract', '10'])
def test_a_stalled_recorder_loses_nothing_the_publishers_history_holds(tmp_path, ros_env,
                                                                      history):
    # The recorder subscribes reliable; what it misses while it does not run (SIGSTOP: a
    # scheduling stall of the whole process, DDS threads included) is repaired from the
    # publisher's history. With the graph's publisher QoS (WRITER_HISTORY samples) every
    # joint state is in the bag; with a history of 10, as before, the stall's samples are
    # lost, which shows that the stall is long enough to matter.
    buffer = _socket_buffer_bytes()
    if history == '10' and (buffer is None or buffer > 1_000_000):
        # The control needs a socket buffer that cannot hold the stall (the kernel default);
        # a machine tuned for DDS (deployment.md, "Transport") holds it, and loses nothing.
        pytest.skip(f'net.core.rmem_default = {buffer}: the stall fits in the socket buffer')
    bag_dir = tmp_path / 'stalled'

    def stall(recorder, start):
        time.sleep(max(0.0, start + 0.5 - time.monotonic()))
        os.kill(recorder.pid, signal.SIGSTOP)
        time.sleep(STALL_S)
        os.kill(recorder.pid, signal.SIGCONT)

    published, log = _record(_env(ros_env), tmp_path, bag_dir, stall, duration=2.0,
                             history=history)
    with open_bag(bag_dir) as bag:
        stamps = [m.publish_time_ns for m in bag.messages('/joint_states')]
    expected = [STAMP0_NS + i * 1_000_000 for i in range(published)]
    if history == 'contract':
        assert stamps == expected, (len(stamps), published, log)
    else:
        assert len(stamps) < published - STALL_S * RATE_HZ / 2, (len(stamps), published)


def test_sigterm_on_sim_time_logs_clock_time(tmp_path, ros_env):
    bag_dir = tmp_path / 'sim'
    env = _env(ros_env)
    publisher = _publisher(env, duration=1.0, linger=0.5, clock=True)
    recorder = _recorder(env, _params_file(tmp_path, bag_dir), '-p', 'use_sim_time:=true')
    try:
        _read_json(publisher, 60)
        published = _read_json(publisher, 30)['published']
        publisher.wait(timeout=30)
        log = _stop(recorder, signal.SIGTERM)
    finally:
        for proc in (publisher, recorder):
            if proc.poll() is None:
                proc.kill()
    assert recorder.returncode == 0, log
    with open_bag(bag_dir) as bag:  # finished: summary and footer present
        records = {m.name: m.data for m in bag.metadata()}
        counts = {t.name: t.message_count for t in bag.summary().topics.values()}
        logs = [m.log_time_ns for m in bag.messages(decode=False)]
    assert records['fj']['clock_mode'] == 'sim_time'
    assert records['recording']['stop_reason'] == 'SIGTERM'
    assert counts == {'/joint_states': published, '/torque_command': published,
                      '/clock': published}  # /clock is added on simulated time
    # Log time is the node clock, i.e. the published /clock (1000 s + i ms), not wall time;
    # messages that arrive before the first /clock are held and logged at that clock time.
    assert logs == sorted(logs)
    assert STAMP0_NS <= logs[0] and logs[-1] <= STAMP0_NS + int(RUN_S * 1e9)


@pytest.mark.parametrize('case', ['output_under_a_file', 'not_enough_space', 'existing_bag'])
def test_unusable_output_is_a_clear_error_at_start(tmp_path, ros_env, case):
    extra = []
    if case == 'output_under_a_file':
        (tmp_path / 'a_file').write_text('x')
        output, expected = tmp_path / 'a_file' / 'bag', 'cannot create the output directory'
    elif case == 'not_enough_space':
        output, expected = tmp_path / 'bag', 'less than min_free_space_mb'
        extra = ['-p', 'min_free_space_mb:=1000000000.0']
    else:
        output, expected = tmp_path / 'bag', 'already holds a bag'
        output.mkdir()
        (output / 'metadata.yaml').write_text('x')
    proc = subprocess.run(
        [sys.executable, '-m', 'fj_control.bag.recorder_node', '--ros-args', '-p',
         f'output:={output}', *extra], capture_output=True, text=True, env=_env(ros_env),
        timeout=60, check=False)
    assert proc.returncode == 1, proc.stderr
    assert 'cannot record' in proc.stderr and expected in proc.stderr, proc.stderr
    if case == 'not_enough_space':
        assert not output.exists()  # the directory it created for the probe is removed


# -- failures during the recording, in-process (no publisher needed) -------------------------

@pytest.fixture
def node(tmp_path):
    import rclpy
    from rclpy.parameter import Parameter

    from fj_control.bag.recorder_node import RecorderNode

    rclpy.init()
    recorder = RecorderNode(parameter_overrides=[
        Parameter('output', value=str(tmp_path / 'bag')),
        Parameter('topics', value=['torque_command']), Parameter('discovery_timeout', value=0.0)])
    yield recorder
    recorder.destroy_node()
    rclpy.shutdown()


def _float64(value):
    return b'\x00\x01\x00\x00' + struct.pack('<d', value)  # CDR little-endian Float64


def test_write_error_stops_loudly_with_status_1(node, monkeypatch, capfd):
    topic = node._topics[0]
    node._write(topic, _float64(1.0), 5)
    assert not node.failed

    def full(*_args):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(node.bag, 'write_serialized', full)
    node._write(topic, _float64(2.0), 6)
    assert node.stop_reason == 'error' and 'No space left on device' in node.failed
    assert node.finish() == 1
    err = capfd.readouterr().err
    assert 'RECORDING STOPPED' in err and 'the recording failed' in err
    with open_bag(node.output) as bag:  # what was written before the error is kept
        assert bag.summary().message_count == 1


def test_low_disk_during_recording_finishes_the_bag_with_status_1(node, monkeypatch):
    from collections import namedtuple

    import fj_control.bag.recorder_node as recorder_module

    usage = namedtuple('usage', 'total used free')
    monkeypatch.setattr(recorder_module.shutil, 'disk_usage',
                        lambda _path: usage(2 ** 30, 2 ** 30 - 2 ** 20, 2 ** 20))
    node._housekeeping()
    assert node.stop_reason == 'error' and 'left on the file system' in node.failed
    assert node.finish() == 1
    with open_bag(node.output) as bag:  # complete, with the end record saying why
        records = {m.name: m.data for m in bag.metadata()}
    assert 'left on the file system' in records['recording']['error']


class _LossyClient:
    """A parameter service client whose first ``lost`` requests are never answered."""

    def __init__(self, response, lost):
        self.response, self.lost, self.requests = response, lost, 0

    def service_is_ready(self):
        return True

    def call_async(self, _request):
        from rclpy.task import Future

        self.requests += 1
        future = Future()
        if self.requests > self.lost:
            future.set_result(self.response)
        return future


def test_parameter_query_resends_an_unanswered_request(node):
    from rcl_interfaces.msg import ListParametersResult, ParameterValue
    from rcl_interfaces.srv import GetParameters, ListParameters

    import fj_control.bag.recorder_node as recorder_module

    query = recorder_module._ParameterQuery(node, '/elsewhere/plant', timeout=10.0)
    node.destroy_client(query.list_client)
    node.destroy_client(query.get_client)
    names = ListParameters.Response(result=ListParametersResult(names=['stiffness']))
    query.list_client = _LossyClient(names, lost=2)
    query.get_client = _LossyClient(
        GetParameters.Response(values=[ParameterValue(type=3, double_value=17.5)]), lost=1)
    node._queries = {query.fqn: query}
    start = time.monotonic()
    for tick in range(8):  # every 0.2 s of a fake clock for 1.6 s
        node._advance_queries(start + 0.2 * tick)
    # list: sent at 0, resent at 0.6 and 1.2 (answered); get: sent at 1.4, not yet resent
    assert (query.list_client.requests, query.get_client.requests) == (3, 1)
    assert not query.finished
    node._advance_queries(start + 2.0)  # RESEND_S after the get: sent again and answered
    assert query.get_client.requests == 2
    assert query.values == {'stiffness': '17.5'} and not query.error
