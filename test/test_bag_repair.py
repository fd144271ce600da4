"""
Crash safety and :func:`fj_control.bag.repair.repair`.

A recorder killed with SIGKILL loses at most about ``flush_interval_s`` of messages, and its
bag is made complete again (chunks, message indexes, summary, ``metadata.yaml``) by repair.
Cutting a finished file at many offsets checks that repair keeps exactly the complete
messages written before the cut.
"""

from __future__ import annotations

import os
from pathlib import Path
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time

from mcap.reader import make_reader
import pytest
from rosbags.highlevel import AnyReader

from fj_control.bag import (
    BagNotFoundError,
    BagWriter,
    NotMcapError,
    open_bag,
    read_metadata_yaml,
    repair,
    RepairError,
    TruncatedBagError,
)

REPO = Path(__file__).resolve().parents[1]
JOINT_STATE = 'sensor_msgs/msg/JointState'
FLOAT64 = 'std_msgs/msg/Float64'
RATE_HZ = 1000
FLUSH_INTERVAL_S = 0.5
RUN_S = 2.0

CHILD = textwrap.dedent("""
    import sys, time
    from fj_control.bag import BagWriter

    bag = BagWriter(sys.argv[1], flush_interval_s=float(sys.argv[2]))
    bag.add_topic('joint_states', 'sensor_msgs/msg/JointState')
    bag.add_topic('torque_command', 'std_msgs/msg/Float64')
    bag.add_metadata('run', {'kind': 'crash-test'})
    period = 1.0 / float(sys.argv[3])
    print('ready', flush=True)
    start = time.monotonic()
    i = 0
    while True:
        i += 1
        log = 1_000_000_000 + i * 1_000_000
        bag.write_message('joint_states', {'name': ['link_joint', 'motor_joint'],
                                           'position': [i * 1e-3, 0.0]}, log)
        data = bag.encode('std_msgs/msg/Float64', {'data': float(i)})
        bag.write_serialized('torque_command', data, log)
        sys.stdout.write(f'{i}\\n')
        sys.stdout.flush()
        delay = start + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
""")


def _child_env():
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO), env.get('PYTHONPATH')]))
    return env


def _read_line(proc, timeout_s):
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, 'child did not report'
    return proc.stdout.readline()


def test_sigkill_loses_at_most_about_the_flush_interval(tmp_path):
    bag_dir = tmp_path / 'killed'
    proc = subprocess.Popen(
        [sys.executable, '-c', CHILD, str(bag_dir), str(FLUSH_INTERVAL_S), str(RATE_HZ)],
        stdout=subprocess.PIPE, env=_child_env(), text=True)
    try:
        assert _read_line(proc, 30.0).strip() == 'ready'
        time.sleep(RUN_S)
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    reported = int(out.split()[-1])  # messages per topic the child had written when killed
    assert reported > RATE_HZ * RUN_S / 4, 'child wrote too little to test anything'

    # The crashed directory still has a metadata.yaml (written at open and after each chunk).
    crashed_meta = read_metadata_yaml(bag_dir)
    assert crashed_meta['version'] == 9
    with pytest.raises(TruncatedBagError, match='fj-bag repair'):
        open_bag(bag_dir)

    result = repair(bag_dir)
    assert result.was_truncated
    recovered = result.messages['joint_states']
    lost = reported - recovered
    # At most about 1 s of messages (flush interval 0.5 s, plus scheduling slack at 1 kHz).
    assert -1 <= lost <= RATE_HZ * 1.0, (reported, recovered)
    assert abs(result.messages['torque_command'] - recovered) <= 1
    assert result.metadata == 1 and result.orphan_messages == 0 and result.bad_chunks == 0
    assert crashed_meta['message_count'] <= result.message_count

    # The repaired bag: summary with statistics, chunk and message indexes, right counts.
    mcap_path = bag_dir / f'{bag_dir.name}_0.mcap'
    with open(mcap_path, 'rb') as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == result.message_count
        assert summary.chunk_indexes
        assert all(ci.message_index_offsets and ci.compression == 'zstd'
                   for ci in summary.chunk_indexes)
        assert [m.name for m in reader.iter_metadata()] == ['run', 'rosbag2']
    meta = read_metadata_yaml(bag_dir)
    assert meta['message_count'] == result.message_count
    assert {t['topic_metadata']['name']: t['message_count']
            for t in meta['topics_with_message_count']} == result.messages
    assert meta['files'][0]['message_count'] == result.message_count
    assert meta['topics_with_message_count'][0]['topic_metadata'][
        'type_description_hash'].startswith('RIHS01_')

    # The recovered messages are exactly the first ones written, contiguous, intact.
    with open_bag(bag_dir) as bag:
        msgs = list(bag.messages('joint_states'))
    assert [m.sequence for m in msgs] == list(range(1, recovered + 1))
    assert [m.log_time_ns for m in msgs] == [1_000_000_000 + i * 1_000_000
                                             for i in range(1, recovered + 1)]
    assert msgs[-1].message.position == [recovered * 1e-3, 0.0]
    with AnyReader([bag_dir]) as independent:
        assert independent.message_count == result.message_count


@pytest.fixture(scope='module')
def finished(tmp_path_factory):
    """Return a small closed bag with several chunks, metadata and an attachment."""
    path = tmp_path_factory.mktemp('src') / 'done'
    with BagWriter(path, chunk_size=2048, fsync=False, custom_data={'who': 'test'}) as bag:
        bag.add_topic('joint_states', JOINT_STATE)
        bag.add_metadata('early', {'a': '1'})
        for i in range(200):
            bag.write_message('joint_states', {'name': ['j'], 'position': [float(i)]}, 100 + i)
            if i == 50:
                bag.add_topic('torque_command', FLOAT64)
                bag.add_attachment('notes.txt', b'hello', 'text/plain', log_time_ns=5)
            if i > 50:
                bag.write_message('torque_command', {'data': -float(i)}, 100 + i)
    return path


def _messages(path):
    with open_bag(path) as bag:
        return [(m.topic, m.log_time_ns, m.sequence, m.data) for m in bag.messages()]


def test_repair_keeps_every_complete_message_before_any_cut(finished, tmp_path):
    mcap_path = finished / f'{finished.name}_0.mcap'
    data = mcap_path.read_bytes()
    original = _messages(finished)
    with open(mcap_path, 'rb') as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) > 5
    counts = []
    cuts = sorted({ci.chunk_start_offset + ci.chunk_length + 1 for ci in chunks[:6]}
                  | {len(data) * k // 13 for k in range(1, 13)} | {len(data) - 1})
    for cut in cuts:
        src = tmp_path / f'cut{cut}.mcap'
        src.write_bytes(data[:cut])
        result = repair(src, tmp_path / f'out{cut}')
        got = _messages(tmp_path / f'out{cut}')
        assert got == original[:len(got)]  # a prefix, in order, bytes intact
        assert result.message_count == len(got)
        assert result.messages.get('joint_states', 0) == sum(
            m[0] == 'joint_states' for m in got)
        meta = read_metadata_yaml(tmp_path / f'out{cut}')
        assert meta['message_count'] == len(got)
        counts.append(len(got))
        src.unlink()
    assert counts == sorted(counts) and counts[-1] == len(original)
    assert counts[0] == 0 and sum(0 < c < len(original) for c in counts) >= 6


def test_repair_recovers_metadata_attachments_and_custom_data(finished, tmp_path):
    bag_dir = tmp_path / 'copy'
    shutil.copytree(finished, bag_dir)
    mcap_path = bag_dir / f'{finished.name}_0.mcap'
    data = mcap_path.read_bytes()
    with open(mcap_path, 'rb') as fh:
        summary = make_reader(fh).get_summary()
    cut = summary.chunk_indexes[-1].chunk_start_offset + 100  # inside the last chunk
    mcap_path.write_bytes(data[:cut])
    result = repair(bag_dir)
    assert result.was_truncated and result.discarded_bytes == 100
    assert result.metadata == 1 and result.attachments == 1
    assert set(result.messages) == {'joint_states', 'torque_command'}
    assert not list(bag_dir.glob('.*repair-tmp'))
    with open_bag(bag_dir) as bag:
        assert [a.name for a in bag.attachments()] == ['notes.txt']
        assert {m.name for m in bag.metadata()} == {'early', 'rosbag2'}
        assert bag.summary().message_count == result.message_count
    meta = read_metadata_yaml(bag_dir)
    assert meta['custom_data'] == {'who': 'test'}
    assert meta['relative_file_paths'] == [mcap_path.name]


def test_repair_of_complete_bag_is_lossless(finished, tmp_path):
    result = repair(finished, tmp_path / 'again.mcap')
    assert not result.was_truncated and result.discarded_bytes == 0
    assert result.metadata_yaml is None
    assert _messages(tmp_path / 'again.mcap') == _messages(finished)


def test_repair_of_file_killed_before_any_chunk(tmp_path):
    writer = BagWriter(tmp_path / 'early', flush_interval_s=60.0)
    writer.add_topic('x', FLOAT64)
    writer.write_message('x', {'data': 1.0}, 1)  # still in memory
    writer._file.abandon()  # what a SIGKILL leaves on disk
    result = repair(tmp_path / 'early')
    assert result.messages == {'x': 0} and result.channels == 1
    with open_bag(tmp_path / 'early') as bag:
        assert bag.summary().topics['x'].type_name == FLOAT64


def test_repair_file_of_another_writer(tmp_path):
    """Schemas and channels inside chunks (mcap_ros2's writer) are recovered too."""
    from mcap_ros2.writer import Writer

    from fj_control.bag import schema_text

    path = tmp_path / 'other.mcap'
    with open(path, 'wb') as fh:
        writer = Writer(fh, chunk_size=512)
        schema = writer.register_msgdef(FLOAT64, schema_text(FLOAT64))
        for i in range(400):
            writer.write_message('torque_command', schema, {'data': float(i)}, log_time=i,
                                 publish_time=i, sequence=i)
        writer.finish()
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    result = repair(path)
    assert 0 < result.messages['torque_command'] < 400
    with open_bag(path) as bag:
        values = [m.message.data for m in bag.messages()]
    assert values == [float(i) for i in range(len(values))]


def test_repair_errors(tmp_path):
    with pytest.raises(BagNotFoundError):
        repair(tmp_path / 'missing')
    (tmp_path / 'foreign.mcap').write_bytes(b'not an mcap file at all')
    with pytest.raises(NotMcapError):
        repair(tmp_path / 'foreign.mcap')
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(RepairError, match='nothing to recover'):
        repair(tmp_path / 'empty.mcap')
