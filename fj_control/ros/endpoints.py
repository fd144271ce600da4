"""
The topic contract's endpoints: publishers, subscriptions, polled subscriptions, stamps.

:func:`publisher` and :func:`subscription` create the contract's endpoints (QoS from
:mod:`fj_control.config.topics`, no per-endpoint event handlers except the incompatible-QoS
report); :class:`PolledSubscription` is a subscription no executor dispatches, whose newest
message the node takes when it needs it; :class:`Throttled` rate-limits a log call before
rclpy's costly logger runs.

QoS (:mod:`fj_control.config.qos`): free-running, subscriptions are best effort and
publishers reliable, so that the graph matches drivers of either kind (a sensor-data
publisher included); in lockstep every endpoint is reliable and keeps all samples. Every
endpoint declares rclpy's standard ``qos_overrides`` parameters (``QoSOverridingOptions``)
for the policies of :data:`fj_control.config.qos.OVERRIDABLE`; a bad override ends the node
at start-up with one line. A subscription that cannot match a publisher (or a driver-facing
publisher a subscriber) reports each such pair once, with both profiles
(:class:`IncompatibleQos`).
"""

from __future__ import annotations

from collections.abc import Callable
import math
import time
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import (
    HistoryPolicy,
    qos_check_compatible,
    QoSCompatibility,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import (  # the declaration itself: PolledSubscription
    _declare_qos_parameters,
    InvalidQosOverridesError,
    QoSOverridingOptions,
)
from rclpy.subscription import Subscription

from fj_control.config.qos import OVERRIDABLE
from fj_control.config.topics import COMMAND_HISTORY, READER_DEPTH, TOPICS
from fj_control.ros.base import FjNode
from fj_control.ros.parameters import StartupError

#: Seconds between two warnings about rejected messages on one topic.
WARN_PERIOD_S = 2.0
#: Period of the incompatible-QoS check of the polled subscriptions (no executor dispatches
#: their QoS events), s.
AUDIT_PERIOD_S = 2.0


class Throttled:
    """
    A log call made at most once every ``period`` s, checked before rclpy's logger runs.

    rclpy's logger inspects the caller's frame on every call, throttled or not, which at
    1 kHz would take the whole budget (docs/performance.md), so the throttle has to come
    first.
    """

    def __init__(self, logger: Any, period: float = WARN_PERIOD_S):
        self.logger = logger
        self.period = period
        self._last = -math.inf

    def __call__(self, level: str, message: str) -> bool:
        """Log ``message`` at ``level`` (``warning``, ``error``) unless logged recently."""
        now = time.monotonic()
        if now - self._last < self.period:
            return False
        self._last = now
        getattr(self.logger, level)(message)
        return True


def qos(topic: str, depth: int | None = None, *, keep_all: bool = False,
        reader: bool = False) -> QoSProfile:
    """
    QoS of a topic of :data:`fj_control.config.topics.TOPICS`; ``depth`` overrides its own.

    ``keep_all`` (lockstep): reliable, history KEEP_ALL. Else KEEP_LAST: a ``reader`` best
    effort (it matches reliable and best-effort writers alike) with :data:`READER_DEPTH`, a
    writer with the topic's reliability and history depth (:data:`WRITER_HISTORY`, the
    commands :data:`COMMAND_HISTORY`). A topic not in the table (a driver's command topic
    renamed by a parameter) is written reliable with the commands' depth.
    """
    row = next((t for t in TOPICS if t.name == topic), None)
    reliable = row.reliable if row is not None else True
    if keep_all:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    if reader:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth or READER_DEPTH,
                          reliability=ReliabilityPolicy.BEST_EFFORT)
    reliability = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=depth or (row.depth if row is not None else COMMAND_HISTORY),
                      reliability=reliability)


#: The ``qos_overrides`` every endpoint declares (rclpy's standard mechanism).
OVERRIDES = QoSOverridingOptions([QoSPolicyKind[p.upper()] for p in OVERRIDABLE])


def _overridable(node: Node, topic: str, create: Callable[[], Any]) -> Any:
    """Create an endpoint; a bad ``qos_overrides`` value is a :class:`StartupError`."""
    try:
        return create()
    except (InvalidParameterTypeException, InvalidParameterValueException,
            InvalidQosOverridesError, RuntimeError) as exc:
        # rclpy raises RuntimeError for a policy value it does not know.
        raise StartupError(f'{node.get_name()}: qos_overrides.{node.resolve_topic_name(topic)}'
                           f'.*: {exc}') from None


def describe(profile: QoSProfile) -> str:
    """Return the policies of ``profile`` that decide matching, as one line."""
    history = profile.history.name.lower()
    if profile.history == HistoryPolicy.KEEP_LAST:
        history += f' {profile.depth}'
    text = (f'{profile.reliability.name.lower()}, {profile.durability.name.lower()}, '
            f'{history}')
    if profile.deadline.nanoseconds not in (0, _INFINITE_NS):
        text += f', deadline {profile.deadline.nanoseconds * 1e-9:g} s'
    if profile.liveliness.name.lower() not in ('automatic', 'system_default'):
        text += f', liveliness {profile.liveliness.name.lower()}'
    return text


#: rmw's "infinite" duration as the graph reports it.
_INFINITE_NS = 0x7FFFFFFFFFFFFFFF


class IncompatibleQos:
    """
    Report each remote endpoint whose QoS cannot match ``profile`` once, with both profiles.

    Called by a QoS event (``incompatible_qos``) or a periodic check; it looks up the other
    side's endpoints in the ROS graph and logs one warning per new incompatible one (by
    its gid): topic, both nodes, both profiles and rmw's reason. ``reports`` keeps the texts.
    """

    def __init__(self, node: Node, topic: str, profile: QoSProfile, *, reader: bool):
        self.node = node
        self.topic = node.resolve_topic_name(topic)
        self.profile = profile
        self.reader = reader
        self.seen: set[tuple[int, ...]] = set()
        self.reports: list[str] = []

    def __call__(self, event: Any = None) -> None:
        node = self.node
        others = (node.get_publishers_info_by_topic(self.topic) if self.reader
                  else node.get_subscriptions_info_by_topic(self.topic))
        for info in others:
            pair = (info.qos_profile, self.profile) if self.reader else (
                self.profile, info.qos_profile)
            compatibility, reason = qos_check_compatible(*pair)
            gid = tuple(info.endpoint_gid)
            if compatibility != QoSCompatibility.ERROR or gid in self.seen:
                continue
            self.seen.add(gid)
            ours, theirs = ('subscription', 'publisher') if self.reader else (
                'publisher', 'subscription')
            remote = f'{info.node_namespace.rstrip("/")}/{info.node_name}'
            text = (f'{self.topic}: QoS incompatible, no messages will flow: this {ours} '
                    f'({node.get_fully_qualified_name()}) has {describe(self.profile)}; the '
                    f'{theirs} of {remote} has {describe(info.qos_profile)} '
                    f'({reason.strip()}); set qos_overrides.{self.topic}.{ours}.* on '
                    'one side (docs/deployment.md)')
            self.reports.append(text)
            node.get_logger().warning(text)


class _QosAudit:
    """The periodic incompatible-QoS check of one owner's polled subscriptions."""

    def __init__(self, owner: Node):
        self.checks: list[IncompatibleQos] = []
        self.timer = owner.create_timer(AUDIT_PERIOD_S, self._run,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _run(self) -> None:
        for check in self.checks:
            check()

    @staticmethod
    def of(owner: Node) -> _QosAudit:
        audit = getattr(owner, '_fj_qos_audit', None)
        if audit is None:
            audit = owner._fj_qos_audit = _QosAudit(owner)
        return audit


def _lockstep(node: Node) -> bool:
    return isinstance(node, FjNode) and node.loop.lockstep


def publisher(node: Node, msg_type: Any, topic: str, *, report_incompatible: bool = False
              ) -> Any:
    """
    Create a publisher of a contract topic, with its QoS and without QoS event handlers.

    In lockstep the history is KEEP_ALL: a reliable writer then keeps every sample until each
    reliable reader has it, so a reader that falls behind the simulation (a recorder, a test
    on a loaded machine) or joins while the first steps go out slows the steps down instead
    of losing samples (with KEEP_LAST a burst longer than the depth is gone for that reader).
    Free-running, a late sample is worth less than a lost one: the topic's KEEP_LAST depth.

    rclpy gives every endpoint two default event handlers, each one more entity that the
    single-threaded executor polls on every wake-up; publishers go without them. The
    subscriptions keep the incompatible-QoS report (:func:`subscription`), and so does a
    publisher whose readers are not ours (``report_incompatible``: a driver's command topic).
    The profile takes the node's ``qos_overrides``.
    """
    profile = qos(topic, keep_all=_lockstep(node))
    if report_incompatible:
        report = IncompatibleQos(node, topic, profile, reader=False)
        callbacks = PublisherEventCallbacks(incompatible_qos=report,
                                            use_default_callbacks=False)
    else:
        callbacks = PublisherEventCallbacks(use_default_callbacks=False)
    pub = _overridable(node, topic, lambda: node.create_publisher(
        msg_type, topic, profile, event_callbacks=callbacks, qos_overriding_options=OVERRIDES))
    pub.incompatible = report if report_incompatible else None
    return pub


def subscription(node: Node, msg_type: Any, topic: str, callback: Callable[[Any], None],
                 depth: int | None = None) -> Any:
    """
    Create a subscription of a contract topic; it reports publishers of incompatible QoS.

    ``depth`` 1 is for a free-running consumer of the latest value only: a busy node then
    skips stale messages instead of working through a backlog (each one a period of delay).
    Without ``depth``, lockstep readers keep all (see :func:`publisher`). Free-running the
    reader is best effort (:func:`qos`). The profile takes the node's ``qos_overrides``
    (rclpy's rule: two subscriptions of one topic in one node share them, the first one's
    profile the default of both); ``sub.incompatible`` is its :class:`IncompatibleQos`
    report.
    """
    profile = qos(topic, depth, keep_all=depth is None and _lockstep(node), reader=True)
    report = IncompatibleQos(node, topic, profile, reader=True)
    sub = _overridable(node, topic, lambda: node.create_subscription(
        msg_type, topic, callback, profile, qos_overriding_options=OVERRIDES,
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=report,
                                                   use_default_callbacks=False)))
    sub.incompatible = report
    return sub


class _ReaderNodes:
    """
    One never-spun node per owner node, holding the owner's polled subscriptions.

    An executor dispatches the subscriptions of the nodes added to it, and rclpy has no public
    way to keep one subscription of a node out of an executor (the events executor ignores
    callback groups): a subscription of a node that no executor knows is never dispatched,
    and its newest messages wait in its reader until taken. The reader node shares the
    owner's context (one DDS participant per context) and namespace, and is hidden
    (``_<owner>_polled``: ``ros2 node list`` leaves it out, the recorder queries no parameters
    of it); it takes no global arguments (the owner has already resolved and remapped the
    topic names) and starts neither parameter services nor rosout.
    """

    _nodes: dict[int, tuple[Node, int]] = {}

    @classmethod
    def acquire(cls, owner: Node) -> Node:
        key = id(owner)
        entry = cls._nodes.get(key)
        if entry is None:
            reader = Node(f'_{owner.get_name()}_polled', namespace=owner.get_namespace(),
                          context=owner.context, use_global_arguments=False,
                          start_parameter_services=False, enable_rosout=False)
            entry = (reader, 0)
        cls._nodes[key] = (entry[0], entry[1] + 1)
        return entry[0]

    @classmethod
    def release(cls, owner: Node) -> None:
        key = id(owner)
        reader, count = cls._nodes[key]
        if count > 1:
            cls._nodes[key] = (reader, count - 1)
            return
        del cls._nodes[key]
        reader.destroy_node()


def _never_dispatched(_msg: Any) -> None:
    """Do nothing: no executor knows the node of a polled subscription, so this never runs."""


class PolledSubscription:
    """
    A subscription that no executor dispatches: the owner takes its messages when it needs them.

    Free-running, the controller needs the reference and the disturbance estimate only when a
    joint state arrives, and the plant the command only at its tick: a callback per message
    would wake the process three times per period instead of once (docs/performance.md); the
    recorder takes everything it records at its own poll. The subscription belongs to a
    reader node that no executor spins (:class:`_ReaderNodes`); the topic is resolved by the
    owner (its namespace and remappings apply).

    Parameters
    ----------
    node
        The owner.
    msg_type
        The message class.
    topic
        Topic name as the owner would use it (relative names resolve in its namespace).
    qos_profile
        QoS; default the contract's reader QoS with history depth 1 (only the newest message
        is kept), which then takes the owner's ``qos_overrides`` (declared by the owner: the
        reader node takes no parameters) and is checked for incompatible publishers every
        :data:`AUDIT_PERIOD_S` (no executor dispatches the reader's QoS events). A given
        profile is used as it is (the recorder's, matched to what the publishers offer).
    raw
        Take serialized bytes instead of message objects.

    """

    def __init__(self, node: Node, msg_type: Any, topic: str,
                 qos_profile: QoSProfile | None = None, *, raw: bool = False):
        self.node = node
        self.msg_type = msg_type
        self.raw = raw
        self.topic = node.resolve_topic_name(topic)
        self.incompatible: IncompatibleQos | None = None
        if qos_profile is None:
            profile = qos(topic, 1, reader=True)
            _overridable(node, topic, lambda: _declare_qos_parameters(
                Subscription, node, self.topic, profile, OVERRIDES))
            self.incompatible = IncompatibleQos(node, self.topic, profile, reader=True)
            _QosAudit.of(node).checks.append(self.incompatible)
        else:
            profile = qos_profile
        self._reader = _ReaderNodes.acquire(node)
        self.sub = self._reader.create_subscription(
            msg_type, self.topic, _never_dispatched, profile, raw=raw,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._destroyed = False

    def take(self) -> tuple[Any, int] | None:
        """Return ``(newest message, received_timestamp ns)`` since the last take, or None."""
        newest = None
        handle = self.sub.handle
        while True:
            with handle:
                taken = handle.take_message(self.msg_type, self.raw)
            if taken is None:
                return newest
            msg, info = taken
            newest = (msg, info['received_timestamp'])

    def take_all(self, limit: int) -> list[tuple[Any, dict]]:
        """Return up to ``limit`` waiting ``(message, message_info)`` pairs, oldest first."""
        handle = self.sub.handle
        out = []
        for _ in range(limit):
            with handle:
                taken = handle.take_message(self.msg_type, self.raw)
            if taken is None:
                break
            out.append(taken)
        return out

    def get_publisher_count(self) -> int:
        """Return the number of publishers matched to the subscription."""
        return self.sub.get_publisher_count()

    def destroy(self) -> None:
        """Destroy the subscription (and the reader node with the owner's last one)."""
        if self._destroyed:
            return
        self._destroyed = True
        if self.incompatible is not None:
            _QosAudit.of(self.node).checks.remove(self.incompatible)
        self._reader.destroy_subscription(self.sub)
        _ReaderNodes.release(self.node)


def stamp_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_stamp(header: Any, ns: int) -> None:
    """Set ``header.stamp`` from integer nanoseconds."""
    header.stamp.sec, header.stamp.nanosec = divmod(ns, 1_000_000_000)
