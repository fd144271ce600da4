"""
Replay a bag into the ROS graph, or re-run the estimator (and controller) offline on it.

Play (ROS): republish the stored CDR bytes at the recorded timing (by log time), with the
QoS stored for each topic:

  fj-replay BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [HZ]]

``--clock`` publishes ``/clock`` with the bag time being played (for ``use_sim_time`` nodes)
and then does not replay a ``/clock`` topic stored in the bag. Ctrl-C stops cleanly.

Re-run (no ROS): feed the bag's ``joint_states`` (positions, velocities, motor effort as the
applied torque) through a fresh estimator built from params files, in the bag's order with dt
from the stamps, and compare its disturbance estimates with the recorded
``disturbance_estimate`` at equal stamps. With ``--rerun-controller`` also feed joint
states, references and disturbance estimates through the controller and compare with the
recorded ``torque_command``: one step per stamp that has all three inputs, t = the stamp
(lockstep and fj-simulate bags, where this is what the controller did), or, for a
free-running recording, one step per recorded torque with the latest inputs before it by
log time (the controller's own timer is not recorded: an approximation):

  fj-replay --rerun-estimator PARAMS.yaml [--rerun-estimator MORE.yaml] [-p NODE.P:=V]
            [--rerun-controller] [--out NEW_BAG] BAG

This is how an estimator change is evaluated on data recorded from a real joint: the new
estimates go to ``disturbance_estimate_rerun`` (and ``torque_command_rerun``) of NEW_BAG,
next to everything the source bag held. A simulated or lockstep bag re-run with its own
params files gives differences of exactly zero (same arithmetic on the same inputs).
Exit status: 0; 1 if the bag cannot be read or written, or ``--expect-match`` fails; 2 for
invalid arguments or params.

Examples
--------
fj-replay runs/20250314T091500Z --rate 0.5 --topics joint_states reference
fj-replay out/sim --clock 200 --loop
fj-replay --rerun-estimator config/default.yaml -p estimator.filter_constant:=0.005 runs/r1
fj-replay --rerun-estimator config/default.yaml --rerun-controller runs/r1 --out runs/r1-rerun

"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import signal
import sys
import time
from typing import Any

from fj_control import __version__
from fj_control.bag import BagError, BagWriter, open_bag
from fj_control.config.graph import check_params, RECORDER_PRIORITY
from fj_control.config.joint_states import FieldCheck, pick_joints
from fj_control.config.schema import load_node, make_component, RealtimeParams, to_ros_parameters
from fj_control.config.topics import FLOAT64, float64, JOINT_STATE, joint_state
from fj_control.core.params import ParamsError
from fj_control.core.sampling import period_ns, Sampler
from fj_control.core.signals import DisturbanceEstimate, JointMeasurement, Reference
from fj_control.core.trajectories import shift_reference

#: Default names of the re-run outputs; next to the inputs in a bag with absolute or
#: namespaced names (``/disturbance_estimate_rerun``), see :attr:`RerunResult.estimate_topic`.
RERUN_ESTIMATE_TOPIC = 'disturbance_estimate_rerun'
RERUN_TORQUE_TOPIC = 'torque_command_rerun'
ESTIMATE_CHANNELS = ('delta1_hat', 'delta2_hat')


# -- re-run (pure) ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ChannelDiff:
    """Re-run minus recorded for one channel, over the matched samples."""

    name: str
    count: int
    max_abs: float
    rms: float
    recorded_rms: float

    def as_dict(self) -> dict[str, Any]:
        return {'count': self.count, 'max_abs_diff': self.max_abs, 'rms_diff': self.rms,
                'recorded_rms': self.recorded_rms}


@dataclass
class RerunResult:
    """
    What a re-run computed and how it compares with the recording.

    Attributes
    ----------
    estimates
        ``(log_time_ns, stamp_ns, delta1_hat, delta2_hat)`` per joint state used.
    estimator
        Differences per estimate channel (empty if nothing matched).
    torques
        ``(index of the torque_command in the bag, tau)`` per controller step.
    controller
        Torque difference (``torque``), when the controller was re-run.
    notes
        Skipped or unmatched samples, in words.
    topics
        Contract name -> the bag's name of each input topic found.
    estimate_topic, torque_topic
        Names for the re-run outputs, next to the inputs (``/ns/disturbance_estimate_rerun``).

    """

    joint_states: int = 0
    estimates: list[tuple[int, int, float, float]] = field(default_factory=list)
    estimator: dict[str, ChannelDiff] = field(default_factory=dict)
    unmatched_recorded: int = 0
    unmatched_rerun: int = 0
    torques: list[tuple[int, float]] = field(default_factory=list)
    controller: dict[str, ChannelDiff] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    groups: dict[str, Any] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)
    estimate_topic: str = RERUN_ESTIMATE_TOPIC
    torque_topic: str = RERUN_TORQUE_TOPIC

    def as_dict(self) -> dict[str, Any]:
        return {
            'joint_states': self.joint_states,
            'estimator': {k: v.as_dict() for k, v in self.estimator.items()},
            'unmatched_recorded_estimates': self.unmatched_recorded,
            'unmatched_rerun_estimates': self.unmatched_rerun,
            'controller': {k: v.as_dict() for k, v in self.controller.items()},
            'notes': self.notes,
        }


def bag_topic(topics: Iterable[str], name: str) -> str | None:
    """
    Find a topic of the contract in a bag; return its name there, or None.

    The exact name, else the name with or without the leading slash (``joint_states`` is
    ``/joint_states`` of a root-namespace recording), else the one topic ending in ``/name``
    (a namespaced recording).

    Raises
    ------
    BagError
        If several topics match (name one exactly).

    """
    names = list(topics)
    if name in names:
        return name
    bare = name.lstrip('/')
    hits = [n for n in names if n.lstrip('/') == bare]
    if not hits and not name.startswith('/'):
        hits = [n for n in names if n.endswith('/' + bare)]
    if len(hits) > 1:
        raise BagError(f'topic {name!r} matches several topics of the bag '
                       f'({", ".join(sorted(hits))}); name one exactly')
    return hits[0] if hits else None


def _stamp_ns(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _index(names: Sequence[str], name: str, fallback: int) -> int:
    try:
        return list(names).index(name)
    except ValueError:
        return fallback if not names else -1


def _diff(name: str, pairs: list[tuple[float, float]]) -> ChannelDiff:
    if not pairs:
        return ChannelDiff(name, 0, math.nan, math.nan, math.nan)
    diffs = [a - b for a, b in pairs]
    return ChannelDiff(name, len(pairs), max(abs(d) for d in diffs),
                       math.sqrt(sum(d * d for d in diffs) / len(diffs)),
                       math.sqrt(sum(b * b for _, b in pairs) / len(pairs)))


class _JointReader:
    """
    Extract the estimator's inputs from decoded JointState messages, by the nodes' rule.

    :func:`fj_control.config.joint_states.pick_joints` with what the estimator uses: link
    and motor position and velocity and the motor's effort (the torque applied), finite.
    """

    def __init__(self, link: str, motor: str) -> None:
        self.joints = (link, motor)
        self.checks = {'position': FieldCheck(self.joints), 'velocity': FieldCheck(self.joints),
                       'effort': FieldCheck((motor,))}
        self.missing = 0

    def sample(self, msg: Any) -> tuple[float, float, float, float, float] | None:
        picked = pick_joints(list(msg.name), (msg.position, msg.velocity, msg.effort),
                             self.joints, self.checks)
        if isinstance(picked, str):
            self.missing += 1
            return None
        (q, th), (qd, thd), effort = picked
        return q, qd, th, thd, effort[1]


def rerun(bag_path: Path | str, files: Sequence[str | Path], overrides: Iterable[str] = (),
          *, controller: bool = False, controller_estimates: str = 'recorded',
          controller_pairing: str = 'auto') -> RerunResult:
    """
    Re-run the estimator (and optionally the controller) on a bag's recorded inputs.

    Parameters
    ----------
    bag_path
        Bag directory or ``.mcap`` file with ``joint_states`` (and ``disturbance_estimate``,
        ``reference``, ``torque_command`` for the comparisons).
    files, overrides
        Params files and ``NODE.PARAM:=VALUE`` overrides (as for fj-simulate).
    controller
        Also re-run the controller at each recorded ``torque_command``.
    controller_estimates
        ``recorded``: the controller gets the recorded ``disturbance_estimate`` (isolates a
        controller change); ``rerun``: the re-run estimates.
    controller_pairing
        ``stamp``: one torque per stamp with all three inputs, t = the stamp (exact for
        lockstep and fj-simulate bags); ``log``: the latest inputs before each recorded
        torque, t and dt from the torques' log times (a free-running controller's timer; an
        approximation); ``auto``: ``stamp`` if the bag's clock mode is lockstep or offline.

    Raises
    ------
    ParamsError
        For invalid params files or overrides.
    BagError
        If the bag cannot be read or lacks ``joint_states``.

    """
    files, overrides = list(files), list(overrides)
    check_params(files, overrides)
    result = RerunResult()
    est_groups = load_node(files, 'estimator', '/', overrides)
    result.groups['estimator'] = est_groups
    loop = est_groups['loop']
    estimator = make_component('estimator', est_groups)
    nominal_ns = period_ns(loop.rate_hz)
    joints = _JointReader(loop.link_joint, loop.motor_joint)
    with open_bag(bag_path) as bag:
        topics = bag.summary().topics
        for name in ('joint_states', 'disturbance_estimate', 'reference', 'torque_command'):
            found = bag_topic(topics, name)
            if found is not None:
                result.topics[name] = found
        if 'joint_states' not in result.topics:
            raise BagError(f'{bag_path} has no joint_states topic to re-run the estimator on '
                           f'(topics: {", ".join(topics) or "none"})')
        js_topic = result.topics['joint_states']
        prefix = js_topic[:-len('joint_states')]
        result.estimate_topic = result.topics.get(
            'disturbance_estimate', prefix + 'disturbance_estimate') + '_rerun'
        result.torque_topic = result.topics.get('torque_command',
                                                prefix + 'torque_command') + '_rerun'
        recorded: dict[int, tuple[float, float]] = {}
        if 'disturbance_estimate' in result.topics:
            for m in bag.messages(result.topics['disturbance_estimate']):
                msg = m.message
                i = _index(msg.name, loop.link_joint, 0)
                j = _index(msg.name, loop.motor_joint, 1)
                if i >= 0 and j >= 0 and len(msg.effort) > max(i, j):
                    recorded[_stamp_ns(msg)] = (msg.effort[i], msg.effort[j])
        else:
            result.notes.append('the bag has no disturbance_estimate: nothing to compare with')
        prev: int | None = None
        skipped = 0
        rerun_by_stamp: dict[int, tuple[float, float]] = {}
        for m in bag.messages(js_topic):
            result.joint_states += 1
            stamp = _stamp_ns(m.message)
            sample = joints.sample(m.message)
            if sample is None:
                continue
            if prev is not None and stamp <= prev:
                skipped += 1
                continue
            dt = (stamp - prev) * 1e-9 if prev is not None else nominal_ns * 1e-9
            prev = stamp
            d1, d2 = estimator.step(dt=dt, measurement=JointMeasurement(*sample[:4]),
                                    applied_torque=sample[4])
            result.estimates.append((m.log_time_ns, stamp, d1, d2))
            rerun_by_stamp[stamp] = (d1, d2)
        if skipped:
            result.notes.append(f'{skipped} joint states skipped: stamp not after the previous')
        if joints.missing:
            result.notes.append(f'{joints.missing} joint states without {loop.link_joint} and '
                                f'{loop.motor_joint} positions, velocities and efforts')
        pairs = [(rerun_by_stamp[s], recorded[s]) for s in rerun_by_stamp if s in recorded]
        result.unmatched_rerun = len(rerun_by_stamp) - len(pairs)
        result.unmatched_recorded = sum(1 for s in recorded if s not in rerun_by_stamp)
        if pairs:
            for k, name in enumerate(ESTIMATE_CHANNELS):
                result.estimator[name] = _diff(name, [(a[k], b[k]) for a, b in pairs])
        if controller:
            _rerun_controller(bag, files, overrides, result, rerun_by_stamp,
                              controller_estimates, controller_pairing, nominal_ns)
    return result


def _rerun_controller(bag: Any, files: list, overrides: list, result: RerunResult,
                      rerun_by_stamp: dict[int, tuple[float, float]], estimates: str,
                      pairing: str, nominal_ns: int) -> None:
    groups = load_node(files, 'controller', '/', overrides)
    result.groups['controller'] = groups
    loop = groups['loop']
    ctl = make_component('controller', groups)
    needed = ['joint_states', 'reference', 'torque_command']
    if estimates == 'recorded':
        needed.append('disturbance_estimate')
    absent = [t for t in needed if t not in result.topics]
    if absent:
        result.notes.append(f'controller not re-run: the bag lacks {", ".join(absent)}')
        return
    if pairing == 'auto':
        records = {m.name: m.data for m in bag.metadata()}
        mode = records.get('fj', {}).get('clock_mode', '')
        pairing = 'stamp' if mode in ('offline', 'lockstep') else 'log'
        result.notes.append(f'controller inputs paired by {pairing} (clock mode '
                            f'{mode or "unknown"})')
    role = {result.topics[t]: t for t in needed}
    joints = _JointReader(loop.link_joint, loop.motor_joint)
    by_stamp: dict[str, dict[int, Any]] = {
        'joint_states': {}, 'reference': {}, 'estimate': {}, 'torque_command': {}}
    latest: dict[str, Any] = {}
    steps: list[tuple[int, float, float, tuple, tuple, tuple, float]] = []
    waiting = not_answers = 0
    # Free-running, the node answers each new joint state at once (fj_control.core.sampling:
    # t since the first joint state controlled, dt between the stamps answered), with the
    # newest reference moved to that stamp and the newest estimate, which is the previous
    # joint state's: a torque is paired with the joint state received last before it.
    sampler = Sampler(nominal_ns)
    previous_state: int | None = None
    for m in bag.messages([result.topics[t] for t in needed]):
        msg = m.message
        kind = role[m.topic]
        if kind == 'torque_command':
            index = len(by_stamp['torque_command'])
            by_stamp['torque_command'][index] = msg.data
            if pairing != 'log':
                continue
            if any(k not in latest for k in ('joint_states', 'reference', 'estimate')):
                waiting += 1
                continue
            stamp, state = latest['joint_states']
            if not sampler.is_new(stamp):
                not_answers += 1  # a zero torque of a fault, not an answer to a joint state
                continue
            t, dt = sampler.step(stamp)
            ref_stamp, (yd, yd_rate, yd_acc) = latest['reference']
            ref = shift_reference(yd, yd_rate, yd_acc, (stamp - ref_stamp) * 1e-9)
            steps.append((index, t, dt, state, ref, latest['estimate'], msg.data))
            continue
        stamp = _stamp_ns(msg)
        if kind == 'joint_states':
            value = joints.sample(msg)
            if value is not None and estimates == 'rerun':
                if pairing == 'stamp' and stamp in rerun_by_stamp:
                    by_stamp['estimate'][stamp] = rerun_by_stamp[stamp]
                elif previous_state in rerun_by_stamp:
                    latest['estimate'] = rerun_by_stamp[previous_state]
            if value is not None:
                latest['joint_states'] = (stamp, value)
                previous_state = stamp
                by_stamp['joint_states'][stamp] = value
            continue
        if kind == 'reference':
            i = _index(msg.name, loop.link_joint, 0)
            ok = i >= 0 and len(msg.position) > i and len(msg.velocity) > i
            acc = msg.effort[i] if ok and len(msg.effort) > i else 0.0
            value = (msg.position[i], msg.velocity[i]) if ok else None
            if value is not None:
                by_stamp['reference'][stamp] = value
                latest['reference'] = (stamp, (*value, acc))
            continue
        else:
            i = _index(msg.name, loop.link_joint, 0)
            j = _index(msg.name, loop.motor_joint, 1)
            ok = i >= 0 and j >= 0 and len(msg.effort) > max(i, j)
            value = (msg.effort[i], msg.effort[j]) if ok else None
            kind = 'estimate'
        if value is not None:
            by_stamp[kind][stamp] = value
            latest[kind] = value
    if pairing == 'stamp':
        # Lockstep and offline: one torque per stamp that has all three inputs, in stamp
        # order, with t = stamp and dt from the stamps (the numbers of fj_control.sim.offline).
        estimates_by_stamp = by_stamp['estimate']
        complete = sorted(s for s in by_stamp['joint_states']
                          if s in by_stamp['reference'] and s in estimates_by_stamp)
        torques = by_stamp['torque_command']
        if len(complete) != len(torques):
            result.notes.append(f'{len(complete)} complete input stamps for {len(torques)} '
                                'torque commands: paired in order, the surplus not compared')
        # Simulated time: stamps are t itself (origin 0).
        lockstep_sampler = Sampler(nominal_ns, origin_ns=0)
        for index, s in enumerate(complete[:len(torques)]):
            t, dt = lockstep_sampler.step(s)
            steps.append((index, t, dt, by_stamp['joint_states'][s],
                          by_stamp['reference'][s], estimates_by_stamp[s], torques[index]))
    if waiting:
        result.notes.append(f'{waiting} torque commands before all controller inputs were '
                            'seen: not compared')
    if not_answers:
        result.notes.append(f'{not_answers} torque commands answer no new joint state (zero '
                            'torque of a fault or a warm-up): not compared')
    pairs: list[tuple[float, float]] = []
    for index, t, dt, js, ref, est, recorded in steps:
        # Eq.(25)-(43) through the core controller.
        tau = ctl.step(t=t, dt=dt, measurement=JointMeasurement(*js[:4]),
                       reference=Reference(ref[0], ref[1]),
                       disturbance=DisturbanceEstimate(est[0], est[1]))
        result.torques.append((index, tau))
        pairs.append((tau, recorded))
    if pairs:
        result.controller['torque'] = _diff('torque', pairs)


def write_rerun_bag(src: Path | str, dst: Path | str, result: RerunResult,
                    files: Sequence[str | Path], overrides: Sequence[str]) -> int:
    """
    Copy a bag and add the re-run estimates (and torques); return the messages written.

    The copy keeps every message with its log and publish times, the QoS, the metadata
    records and attachments; ``disturbance_estimate_rerun`` (JointState, stamp = the joint
    state's) follows each joint state used, ``torque_command_rerun`` each torque compared.
    """
    estimates = {}
    for log, stamp, d1, d2 in result.estimates:
        estimates.setdefault(log, []).append((stamp, d1, d2))
    torques = dict(result.torques)
    groups = result.groups['estimator']
    both = [groups['loop'].link_joint, groups['loop'].motor_joint]
    with open_bag(src) as bag, BagWriter(dst) as out:
        summary = bag.summary()
        for topic in summary.topics.values():
            out.add_topic(topic.name, topic.type_name, topic.qos)
        out.add_topic(result.estimate_topic, JOINT_STATE)
        if result.torques:
            out.add_topic(result.torque_topic, FLOAT64)
        for record in bag.metadata():
            if record.name != 'rosbag2':
                out.add_metadata(record.name, record.data)
        for att in bag.attachments():
            out.add_attachment(att.name, att.data, att.media_type, log_time_ns=att.log_time_ns,
                               create_time_ns=att.create_time_ns)
        out.add_metadata('rerun', {
            'package_version': __version__, 'source_bag': str(src),
            'params_files': json.dumps([str(p) for p in files]),
            'overrides': json.dumps(list(overrides)),
            'comparison': json.dumps(result.as_dict())})
        for node, node_groups in result.groups.items():
            out.add_metadata(f'rerun/parameters/{node}',
                             {k: json.dumps(v) for k, v in
                              to_ros_parameters(node, node_groups).items()})
        for path in files:
            out.add_attachment(f'rerun/{Path(path).name}', Path(path).read_bytes(),
                               'application/yaml', log_time_ns=0)
        used: set[int] = set()
        torque_index = -1
        js_topic = result.topics['joint_states']
        torque_topic = result.topics.get('torque_command')
        for m in bag.messages(decode=False):
            out.write_serialized(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            if m.topic == js_topic and m.log_time_ns in estimates and \
                    m.log_time_ns not in used:
                used.add(m.log_time_ns)
                for stamp, d1, d2 in estimates[m.log_time_ns]:
                    out.write_message(result.estimate_topic,
                                      joint_state(stamp, both, [], [], [d1, d2]),
                                      m.log_time_ns, stamp)
            elif m.topic == torque_topic:
                torque_index += 1
                if torque_index in torques:
                    out.write_message(result.torque_topic, float64(torques[torque_index]),
                                      m.log_time_ns, m.publish_time_ns)
        return out.message_count()


def print_comparison(result: RerunResult, bag_path: Path, out: Any = sys.stdout) -> None:
    """Print the re-run's differences as a table."""
    est = result.groups['estimator']['estimator']
    print(f'estimator re-run on {len(result.estimates)} of {result.joint_states} joint states '
          f'of {bag_path} (filter_constant {est.filter_constant:g} s, '
          f'filter_initialization {est.filter_initialization})', file=out)
    rows = list(result.estimator.values()) + list(result.controller.values())
    if result.estimator:
        print(f'estimates compared at {next(iter(result.estimator.values())).count} stamps; '
              f'{result.unmatched_recorded} recorded without a re-run estimate, '
              f'{result.unmatched_rerun} re-run without a recorded one', file=out)
    if rows:
        print(f'{"channel":<12} {"samples":>8} {"max |diff|":>12} {"RMS diff":>12} '
              f'{"RMS recorded":>13}', file=out)
        for row in rows:
            print(f'{row.name:<12} {row.count:>8} {row.max_abs:>12.3e} {row.rms:>12.3e} '
                  f'{row.recorded_rms:>13.3e}', file=out)
    for note in result.notes:
        print(f'note: {note}', file=out)


# -- play (ROS) -------------------------------------------------------------------------------

def play(args: argparse.Namespace) -> int:
    """Republish the bag; returns the exit status."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    with open_bag(args.bag) as bag:
        summary = bag.summary()
        if args.topics:
            found = {t: bag_topic(summary.topics, t) for t in args.topics}
            unknown = [t for t, name in found.items() if name is None]
            if unknown:
                print(f'fj-replay: {args.bag} has no topic {", ".join(unknown)} (topics: '
                      f'{", ".join(summary.topics)})', file=sys.stderr)
                return 2
            topics = list(dict.fromkeys(found.values()))
        else:
            topics = list(summary.topics)
        if args.clock and '/clock' in topics and not args.topics:
            topics.remove('/clock')  # --clock publishes the playback time instead
        start_ns = summary.start_ns + int(round(args.start_offset * 1e9))
        if summary.message_count and start_ns > summary.end_ns:
            print(f'fj-replay: --start-offset {args.start_offset} s is past the end of the bag '
                  f'({summary.duration_ns / 1e9:.3f} s)', file=sys.stderr)
            return 2
        stop = {'reason': ''}

        def on_signal(signum: int, _frame: Any) -> None:
            stop['reason'] = signal.Signals(signum).name

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        from fj_control.bag.player_node import Player
        player = None
        try:
            player = Player(bag, topics, clock_hz=args.clock or 0.0)
            if args.realtime is not None:
                # After the node exists: its DDS threads get the policy too.
                from fj_control.ros.realtime import start as start_realtime
                start_realtime(RealtimeParams(policy='fifo', priority=args.realtime,
                                              lock_memory=True), player.get_logger())

            def stopped() -> bool:
                return bool(stop['reason'])

            if args.wait_for_subscribers is not None:
                missing = player.wait_for_subscribers(args.wait_for_subscribers, stopped)
                if missing and not args.quiet:
                    print(f'fj-replay: no subscriber on {", ".join(missing)}; playing anyway',
                          file=sys.stderr)
            if args.delay > 0:
                end = time.monotonic() + args.delay
                while time.monotonic() < end and not stopped():
                    time.sleep(0.02)
            stats = player.play(start_ns, args.rate, args.loop, stopped)
            unacked = player.finish() if not stopped() else []
        finally:
            if player is not None:
                player.destroy_node()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            rclpy.try_shutdown()
    if not args.quiet:
        total = sum(stats.published.values())
        how = f'stopped by {stop["reason"]}' if stats.interrupted else 'done'
        print(f'fj-replay: {how}: published {total} messages ('
              + ', '.join(f'{k} {v}' for k, v in stats.published.items())
              + f'){f", /clock {stats.clock_messages}" if stats.clock_messages else ""}; '
              f'{stats.loops} pass(es) at rate {args.rate:g}; latest message '
              f'{stats.max_lateness_s * 1e3:.1f} ms behind schedule')
        if unacked:
            print(f'fj-replay: not acknowledged by every subscriber: {", ".join(unacked)}',
                  file=sys.stderr)
    return 0


# -- command line -----------------------------------------------------------------------------

def _positive(text: str) -> float:
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text}: must be a positive number')
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not value >= 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text}: must be >= 0')
    return value


def parser() -> argparse.ArgumentParser:
    """Command-line interface of fj-replay."""
    p = argparse.ArgumentParser(prog='fj-replay', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', type=Path, metavar='BAG', help='bag directory or .mcap file')
    play_group = p.add_argument_group('play')
    play_group.add_argument('--rate', type=_positive, default=1.0,
                            help='speed factor (2: twice as fast); default 1')
    play_group.add_argument('--start-offset', type=_non_negative, default=0.0, metavar='S',
                            help='skip the first S seconds of the bag')
    play_group.add_argument('--topics', nargs='+', metavar='TOPIC',
                            help='only these topics (default all)')
    play_group.add_argument('--loop', action='store_true', help='play again and again')
    play_group.add_argument('--clock', type=_positive, nargs='?', const=100.0, metavar='HZ',
                            help='publish /clock with the bag time at HZ (default 100) for '
                            'use_sim_time nodes')
    play_group.add_argument('--delay', type=_non_negative, default=0.0, metavar='S',
                            help='wait S seconds after creating the publishers')
    play_group.add_argument('--wait-for-subscribers', type=_non_negative, nargs='?',
                            const=5.0, metavar='TIMEOUT',
                            help='wait (up to TIMEOUT s, default 5) until every topic has '
                            'a subscriber before playing')
    play_group.add_argument('--realtime', type=int, nargs='?', const=RECORDER_PRIORITY,
                            metavar='PRIORITY',
                            help='play at SCHED_FIFO (priority PRIORITY, default '
                            f"{RECORDER_PRIORITY}, the recorder's: below the graph's) with locked "
                            'memory, so that a real-time graph on the same machine does not '
                            'delay the messages (a refusal is a warning; it plays on)')
    play_group.add_argument('--quiet', action='store_true', help='no summary line')
    rerun_group = p.add_argument_group('re-run (offline, no ROS)')
    rerun_group.add_argument('--rerun-estimator', action='append', default=[], type=Path,
                             metavar='PARAMS', help='re-run the estimator with these params '
                             'files (repeat for several, later ones win)')
    rerun_group.add_argument('-p', '--param', action='append', default=[],
                             metavar='NODE.PARAM:=VALUE', help='override one parameter')
    rerun_group.add_argument('--rerun-controller', action='store_true',
                             help='also re-run the controller and compare torque_command')
    rerun_group.add_argument('--controller-estimates', choices=('recorded', 'rerun'),
                             default='recorded', help='disturbance estimates the re-run '
                             'controller gets (default: the recorded ones)')
    rerun_group.add_argument('--controller-pairing', choices=('auto', 'stamp', 'log'),
                             default='auto', help='stamp: one step per stamp with all inputs '
                             '(exact for lockstep and fj-simulate bags); log: latest inputs '
                             'before each recorded torque (free-running, approximate); auto '
                             '(default): by the clock mode of the bag')
    rerun_group.add_argument('--out', type=Path, metavar='NEW_BAG',
                             help='write a copy of the bag with the re-run outputs')
    rerun_group.add_argument('--json', type=Path, metavar='FILE',
                             help='write the comparison as JSON')
    rerun_group.add_argument('--expect-match', type=_non_negative, metavar='TOL',
                             help='exit 1 if a max |diff| exceeds TOL (regression check)')
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = parser().parse_args(argv)
    rerun_mode = bool(args.rerun_estimator)
    if not rerun_mode and (args.rerun_controller or args.out or args.json or args.param
                           or args.expect_match is not None):
        print('fj-replay: --rerun-controller, --out, --json, -p and --expect-match need '
              '--rerun-estimator PARAMS', file=sys.stderr)
        return 2
    if not rerun_mode:
        try:
            return play(args)
        except BagError as exc:
            print(f'fj-replay: {exc}', file=sys.stderr)
            return 1
    try:
        result = rerun(args.bag, args.rerun_estimator, args.param,
                       controller=args.rerun_controller,
                       controller_estimates=args.controller_estimates,
                       controller_pairing=args.controller_pairing)
    except ParamsError as exc:
        print(f'fj-replay: {exc}', file=sys.stderr)
        return 2
    except BagError as exc:
        print(f'fj-replay: {exc}', file=sys.stderr)
        return 1
    print_comparison(result, args.bag)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result.as_dict(), indent=2) + '\n')
    if args.out is not None:
        try:
            n = write_rerun_bag(args.bag, args.out, result, args.rerun_estimator, args.param)
        except BagError as exc:
            print(f'fj-replay: cannot write {args.out}: {exc}', file=sys.stderr)
            return 1
        print(f'wrote {n} messages to {args.out} (re-run estimates on {result.estimate_topic}'
              + (f', torques on {result.torque_topic}' if result.torques else '') + ')')
    if args.expect_match is not None:
        worst = max((d.max_abs for d in [*result.estimator.values(),
                                         *result.controller.values()]), default=math.nan)
        if not worst <= args.expect_match:
            print(f'fj-replay: max |diff| {worst:.3e} exceeds --expect-match '
                  f'{args.expect_match:g}', file=sys.stderr)
            return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
