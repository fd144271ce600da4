"""
Fault latch, reset and restarts of the real controller and estimator nodes, in-process.

The nodes are built in this process (the approach of test_fuzz_handlers, whose helpers are
used) and driven by calling their subscription handlers and the controller's watchdog
directly. The controller's steady clock is a fake (``time.monotonic`` as the controller
module sees it), advanced one control period per sample, with the watchdog run every
:data:`WATCH_FREE_S` of fake time as its timer would: every deadline is then exact. Stamps
are real wall-clock times (the parsers check them against the system clock).

What is checked against independent facts: the latch deadline from ``input_timeout`` and
the watchdog period; zero torque in fault; rho(0) from the ``rho0`` parameter; the
estimator's restart against a freshly built core estimator fed the same sample; the
bound-violation count against the published error and bound.
"""

import math
import time
import types

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from test_fuzz_handlers import build, Capture

from fj_control.config.schema import make_component
from fj_control.core.signals import JointMeasurement
from fj_control.ros import controller_node
from fj_control.ros.controller_node import ControllerNode, WATCH_FREE_S
from fj_control.ros.endpoints import set_stamp
from fj_control.ros.estimator_node import EstimatorNode
from fj_control.ros.health import ERROR, WARN

LINK, MOTOR = 'fj_link', 'fj_motor'
DT = 1e-3
#: Stamps start this far in the past, and may be up to this old (stamp_max_age below).
PAST_NS = 10 * 10**9
#: No auto reset unless a test asks for one (the default's 1 s would clear faults mid-test).
CONTROLLER = dict(warmup=0.0, stamp_max_age=60.0, executor='single_threaded',
                  fault_auto_reset=0.0,
                  # The law as printed (no start blend, no widening): the tests compute its
                  # error, bound and start check by hand.
                  reference_blend='none', bound_widening='none',
                  # Each step's error and bound as a message of its own, captured per step
                  # (the same values as the performance rows: test_command_outputs).
                  telemetry='per_step')
NOT_JS = ('reference', 'disturbance_estimate')


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def joint_state(stamp, q=0.0, th=0.0, qd=0.0, thd=0.0, tau=0.0):
    msg = JointState()
    set_stamp(msg.header, stamp)
    msg.name = [LINK, MOTOR]
    msg.position, msg.velocity, msg.effort = [q, th], [qd, thd], [0.0, tau]
    return msg


def reference(stamp, y=0.0, v=0.0, a=0.0):
    msg = JointState()
    set_stamp(msg.header, stamp)
    msg.name = [LINK]
    msg.position, msg.velocity, msg.effort = [y], [v], [a]
    return msg


def estimate(stamp):
    msg = JointState()
    set_stamp(msg.header, stamp)
    msg.name = [LINK, MOTOR]
    msg.effort = [0.0, 0.0]
    return msg


class Rig:
    """A controller node on a fake steady clock, with its outputs captured."""

    def __init__(self, monkeypatch, **params):
        self.now = 100.0
        fake = types.SimpleNamespace(monotonic=lambda: self.now, time=time.time,
                                     time_ns=time.time_ns)
        monkeypatch.setattr(controller_node, 'time', fake)
        self.node = build(ControllerNode, **{**CONTROLLER, **params})
        self.torques = Capture(self.node, 'torque_command').messages
        self.bounds = Capture(self.node, 'performance_bound').messages
        self.errors = Capture(self.node, 'tracking_error').messages
        self.diagnostics = Capture(self.node, 'diagnostics').messages
        self.stamp = self.js_stamp = time.time_ns() - PAST_NS
        self.next_watch = self.now + WATCH_FREE_S
        self.handle = self.node._handlers
        self.timeout = self.node.params.groups['shell'].input_timeout

    def step(self, q=0.0, inputs=('reference', 'disturbance_estimate', 'joint_states'),
             repeat_js=False):
        """One period: advance the clocks, deliver ``inputs`` (joint state last), watchdog."""
        self.now += DT
        self.stamp += int(DT * 1e9)
        if not repeat_js:
            self.js_stamp = self.stamp
        if 'reference' in inputs:
            self.handle['reference'](reference(self.stamp))
        if 'disturbance_estimate' in inputs:
            self.handle['disturbance_estimate'](estimate(self.stamp))
        if 'joint_states' in inputs:
            self.handle['joint_states'](joint_state(self.js_stamp, q=q))
        while self.now >= self.next_watch:
            self.node._watch_free()
            self.next_watch += WATCH_FREE_S

    def run(self, n, **kwargs):
        for _ in range(n):
            self.step(**kwargs)

    def until(self, predicate, limit=1000, **kwargs):
        """Step until ``predicate()``; return the fake time then (AssertionError if never)."""
        for _ in range(limit):
            self.step(**kwargs)
            if predicate():
                return self.now
        raise AssertionError('condition never reached')

    def reset(self):
        return self.node._on_reset(Trigger.Request(), Trigger.Response())

    def status(self):
        """Publish the diagnostics now; return (level, message, values)."""
        self.node.diagnostics.publish()
        status, = self.diagnostics[-1].status
        return status.level, status.message, {kv.key: kv.value for kv in status.values}

    def rho0(self):
        return self.node.params.groups['performance'].initial_bound


@pytest.fixture
def rig(ros, monkeypatch):
    rigs = []

    def make(**params):
        rigs.append(Rig(monkeypatch, **params))
        return rigs[-1]

    yield make
    for r in rigs:
        r.node.destroy_node()


# --- stale inputs ---------------------------------------------------------------------------

@pytest.mark.parametrize('stale', ['joint_states'])
def test_stale_input_latches_within_input_timeout(rig, stale):
    r = rig()
    r.run(30)
    assert r.node.state == 'controlling' and len(r.torques) == 30
    last = r.now  # the stale input's newest sample arrived now
    others = tuple(n for n in controller_node.INPUTS if n != stale)
    # A stale joint state means nothing arrives to be answered: only the watchdog sees it.
    latched = r.until(lambda: r.node.state == 'fault', inputs=others)
    assert last + r.timeout < latched <= last + r.timeout + WATCH_FREE_S + DT
    assert r.node.faults == 1 and stale in r.node.fault_reason
    assert 'stale input' in r.node.fault_reason
    n = len(r.torques)
    # From the latch on: zero torque on every joint state and on every watchdog tick,
    # even while all inputs are fresh again.
    r.run(20, inputs=others)
    r.run(20)
    zeros = r.torques[n - 1:]
    assert len(zeros) >= 1 + 40 * DT / WATCH_FREE_S
    assert all(m.data == 0.0 and math.copysign(1, m.data) == 1 for m in zeros)
    assert r.node.state == 'fault'  # no auto reset by default
    level, message, values = r.status()
    assert level == ERROR and message.startswith('fault: stale input') and stale in message
    assert values['state'] == 'fault' and values['fault'] == 'true'
    assert values['faults'] == '1' and values['resets'] == '0'


def test_a_stale_reference_is_extrapolated_then_held_never_a_fault(rig):
    r = rig(reference_horizon=0.15)
    y, v, a = 0.1, 0.4, -2.0
    for _ in range(30):
        r.step(inputs=('disturbance_estimate', 'joint_states'))
        r.handle['reference'](reference(r.stamp, y, v, a))
    ref_stamp = r.stamp
    n = len(r.errors)
    r.run(200, inputs=('disturbance_estimate', 'joint_states'))  # no new reference
    assert r.node.state == 'controlling' and r.node.faults == 0
    # Every joint state answered; e = q - y_d with q = 0: y_d as the node moved it.
    assert len(r.errors) == n + 200
    ages = [(ref_stamp + k * int(DT * 1e9) - ref_stamp) * 1e-9 for k in range(1, 201)]
    horizon = 0.15
    want = [-(y + min(t, horizon) * (v + 0.5 * min(t, horizon) * a)) for t in ages]
    got = [m.data for m in r.errors[n:]]
    # The node's Taylor step and this one differ by rounding only.
    assert got == pytest.approx(want, abs=1e-12)
    level, message, values = r.status()
    assert level == WARN and message == 'degraded: reference held'
    assert int(values['reference_held']) > 0 and int(values['reference_extrapolated']) > 0
    r.step()  # a new reference sample: fresh again
    assert r.status()[2]['degraded'] == ''


def test_a_stale_estimate_is_held_never_a_fault(rig):
    r = rig()
    r.run(20)
    r.run(300, inputs=('reference', 'joint_states'))
    assert r.node.state == 'controlling' and r.node.faults == 0
    assert len(r.torques) == 320 and all(math.isfinite(m.data) for m in r.torques)
    level, message, values = r.status()
    assert level == WARN and message == 'degraded: disturbance_estimate held'
    assert int(values['estimate_held']) > 0


def test_fault_auto_reset_is_on_by_default():
    from fj_control.config.shells import ControllerShellParams
    assert ControllerShellParams().fault_auto_reset > 0.0


def test_repeated_joint_state_is_not_fresh(rig):
    r = rig()
    r.run(10)
    steps = r.node.steps
    last = r.now
    # The driver keeps publishing its last sample: nothing new to answer, and stale.
    latched = r.until(lambda: r.node.state == 'fault', repeat_js=True)
    assert r.node.steps == steps
    assert last + r.timeout < latched <= last + r.timeout + WATCH_FREE_S + DT
    assert 'joint_states' in r.node.fault_reason
    assert 'reference' not in r.node.fault_reason
    # Nor does it count as fresh for a reset.
    r.run(5, repeat_js=True)
    response = r.reset()
    assert not response.success and 'joint_states' in response.message
    assert r.node.state == 'fault'


# --- reset ----------------------------------------------------------------------------------

def test_reset_refused_while_stale_then_accepted(rig):
    r = rig()
    r.run(150)
    assert r.bounds[-1].data < 0.5 * r.rho0()  # rho has moved well away from rho(0)
    r.until(lambda: r.node.state == 'fault', inputs=NOT_JS)
    start_time = r.node.controller.start_time
    r.run(5, inputs=NOT_JS)
    response = r.reset()
    assert not response.success
    assert 'joint_states' in response.message
    assert 'reference' not in response.message
    assert 'disturbance_estimate' not in response.message
    assert r.node.state == 'fault' and r.node.resets == 0
    assert r.node.controller.start_time == start_time
    # Fresh again (a new joint state): still latched until asked.
    r.run(3)
    assert r.node.state == 'fault'
    n_bounds = len(r.bounds)
    response = r.reset()
    assert response.success, response.message
    assert r.node.state == 'starting' and r.node.resets == 1
    assert r.node.controller.start_time is None
    # The next joint state starts the controller again: t = 0 of rho.
    steps = r.node.steps
    r.step()
    assert r.node.steps == steps + 1
    assert r.node.state == 'controlling'
    assert len(r.bounds) == n_bounds + 1
    assert r.bounds[-1].data == r.rho0()
    level, _, values = r.status()
    assert values['faults'] == '1' and values['resets'] == '1' and values['fault'] == 'false'
    assert level != ERROR


def test_reset_without_a_fault_changes_nothing(rig):
    r = rig()
    r.run(5)
    response = r.reset()
    assert response.success and 'no fault' in response.message
    assert r.node.state == 'controlling' and r.node.resets == 0


def test_reset_asks_the_estimator_to_restart(rig):
    r = rig()
    estimator = build(EstimatorNode)
    executor = SingleThreadedExecutor()
    for n in (r.node, estimator):
        executor.add_node(n)
    try:
        r.run(5)
        r.until(lambda: r.node.state == 'fault', inputs=NOT_JS)
        r.step()
        deadline = time.monotonic() + 10.0
        while not r.node.estimator_reset.service_is_ready() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert r.node.estimator_reset.service_is_ready()
        assert not estimator._restart
        assert r.reset().success
        deadline = time.monotonic() + 10.0
        while not estimator._restart and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert estimator._restart, 'the estimator never got the reset request'
    finally:
        executor.shutdown()
        estimator.destroy_node()


def test_fault_auto_reset(rig):
    auto = 0.03
    r = rig(fault_auto_reset=auto)
    r.run(10)
    r.until(lambda: r.node.state == 'fault', inputs=NOT_JS)
    # Stale inputs keep it latched however long.
    r.run(100, inputs=NOT_JS)
    assert r.node.state == 'fault'
    fresh = r.now + DT  # the next step brings a new joint state: all fresh from then on
    cleared = r.until(lambda: r.node.state != 'fault')
    # The watchdog starts counting at its first tick with fresh inputs, and clears at the
    # first tick `auto` after that.
    assert fresh + auto <= cleared <= fresh + auto + 2 * WATCH_FREE_S + DT
    assert r.node.resets == 1
    r.step()
    assert r.node.state == 'controlling' and r.bounds[-1].data == r.rho0()


# --- initial error --------------------------------------------------------------------------

@pytest.mark.parametrize('method, q, state', [
    ('ppc', 1.0, 'fault'),           # |e(0)| = rho(0): not inside
    ('ppc', -1.5, 'fault'),
    ('ppc', 0.999, 'controlling'),
    ('pd', 1.5, 'controlling'),      # PD has no bound to start inside
])
def test_initial_error_outside_rho0(rig, method, q, state):
    r = rig(method=method)
    assert r.rho0() == 1.0
    r.step(q=q)
    assert r.node.state == state
    if state == 'fault':
        assert 'initial error' in r.node.fault_reason and r.node.steps == 0
        r.run(10, q=q)
        assert r.torques and all(m.data == 0.0 for m in r.torques)
        level, message, _ = r.status()
        assert level == ERROR and 'initial error' in message
    else:
        assert r.node.steps == 1 and r.node.faults == 0


@pytest.mark.parametrize('q, velocity, state', [
    (1.0015, 2.0, 'controlling'),  # y_d(stamp) = 0.002: |e(0)| = 0.9995
    (0.9995, -2.0, 'fault'),       # y_d(stamp) = -0.002: |e(0)| = 1.0015
])
def test_initial_error_uses_the_reference_at_the_joint_states_stamp(rig, q, velocity, state):
    # The reference was sampled a period before the joint state: e(0) is the error the law
    # sees, against y_d moved to the joint state's stamp (not the raw sample's y_d = 0).
    r = rig()
    r.now += DT
    r.handle['disturbance_estimate'](estimate(r.stamp))
    r.handle['reference'](reference(r.stamp - 1_000_000, y=0.0, v=velocity))
    r.handle['joint_states'](joint_state(r.stamp, q=q))
    assert r.node.state == state
    if state == 'controlling':
        assert r.errors[-1].data == pytest.approx(q - 1e-3 * velocity, abs=1e-12)
        assert abs(r.errors[-1].data) < r.bounds[-1].data == r.rho0()
        assert r.node.controller.bound_violations == 0


# --- diagnostics counters -------------------------------------------------------------------

def test_diagnostics_counters(rig):
    r = rig()
    r.run(5)
    bad_ref = reference(r.stamp, y=math.nan)
    r.handle['reference'](bad_ref)
    missing = reference(r.stamp)
    missing.name = ['elbow']
    r.handle['reference'](missing)
    for _ in range(2):
        bad_js = joint_state(r.stamp)
        bad_js.velocity = [0.0]
        r.handle['joint_states'](bad_js)
    level, message, values = r.status()
    assert level == WARN and message == '4 messages rejected'
    assert values['rejected_reference'] == '2'
    assert values['rejected_reference_non-finite_value'] == '1'
    assert values['rejected_reference_missing_joint'] == '1'
    assert values['rejected_joint_states'] == '2'
    assert values['rejected_joint_states_wrong_array_length'] == '2'
    assert values['rejected_disturbance_estimate'] == '0'
    # Counts since the last report raise the level; the totals stay in the values.
    level, message, values = r.status()
    assert level != WARN or 'rejected' not in message
    assert values['rejected_reference'] == '2'
    # Leave the bound for three periods (|e| = 5 rad >> rho).
    first = len(r.errors)
    r.run(3, q=5.0)
    r.run(5)
    outside = sum(abs(e.data) >= b.data for e, b in zip(r.errors[first:], r.bounds[first:]))
    assert outside == 3
    level, message, values = r.status()
    assert level == WARN and message == '3 periods with |e| >= rho'
    assert values['bound_violations'] == '3'
    r.until(lambda: r.node.state == 'fault', inputs=NOT_JS)
    r.step()
    assert r.reset().success
    _, _, values = r.status()
    assert values['faults'] == '1' and values['resets'] == '1'
    assert values['bound_violations'] == '3'


# --- estimator ------------------------------------------------------------------------------

def sample(k):
    """Return a varied joint state, (q, qd, th, thd, tau), for sample ``k``."""
    t = k * DT
    return (0.3 * math.sin(2 * t), 0.6 * math.cos(2 * t), 0.31 * math.sin(2 * t + 0.1),
            0.62 * math.cos(2 * t + 0.1), 5.0 * math.sin(3 * t))


class EstimatorRig:
    """An estimator node fed samples at given stamps, and core estimators to compare with."""

    def __init__(self, **params):
        self.node = build(EstimatorNode, stamp_max_age=60.0, **params)
        self.out = Capture(self.node, 'disturbance_estimate').messages
        self.base = time.time_ns() - PAST_NS

    def feed(self, k):
        q, qd, th, thd, tau = sample(k)
        self.node._on_joint_state(joint_state(self.base + k * 1_000_000, q=q, th=th, qd=qd,
                                              thd=thd, tau=tau))
        return tuple(self.out[-1].effort)

    def core(self):
        return make_component('estimator', self.node.params.groups)


def core_update(estimator, k, dt):
    *x, applied = sample(k)
    return estimator.step(dt=dt, measurement=JointMeasurement(*x), applied_torque=applied)


@pytest.fixture
def estimator_rig(ros):
    rigs = []

    def make(**params):
        rigs.append(EstimatorRig(**params))
        return rigs[-1]

    yield make
    for r in rigs:
        r.node.destroy_node()


@pytest.mark.parametrize('gap_ms, restart', [(150, True), (50, False)])
def test_estimator_gap_restart(estimator_rig, gap_ms, restart):
    r = estimator_rig()
    assert r.node.params.groups['shell'].max_gap == 0.1
    continued = r.core()
    for k in range(40):
        got = r.feed(k)
        assert got == pytest.approx(core_update(continued, k, DT), rel=1e-12, abs=1e-12)
    k = 39 + gap_ms
    got = r.feed(k)
    across = core_update(continued, k, gap_ms * 1e-3)
    fresh = r.core()
    first = core_update(fresh, k, DT)  # dt of a first sample is unused
    assert r.node.restarts == int(restart)
    if restart:
        assert got == pytest.approx(first, rel=1e-12, abs=1e-12)
        # Not what integrating across the gap gives: the test can tell the two apart.
        assert got != pytest.approx(across, rel=1e-3, abs=1e-3)
        ref = fresh
    else:
        assert got == pytest.approx(across, rel=1e-12, abs=1e-12)
        ref = continued
    # And from there on the filters simply continue.
    for j in range(k + 1, k + 5):
        assert r.feed(j) == pytest.approx(core_update(ref, j, DT), rel=1e-12, abs=1e-12)
    assert r.node.restarts == int(restart)


def test_estimator_reset_service(estimator_rig):
    r = estimator_rig()
    for k in range(30):
        r.feed(k)
    response = r.node._on_reset(Trigger.Request(), Trigger.Response())
    assert response.success
    fresh = r.core()
    assert r.feed(30) == pytest.approx(core_update(fresh, 30, DT), rel=1e-12, abs=1e-12)
    assert r.node.restarts == 1
    for k in range(31, 35):
        assert r.feed(k) == pytest.approx(core_update(fresh, k, DT), rel=1e-12, abs=1e-12)
    assert r.node.restarts == 1


def test_estimator_reset_before_the_first_sample(estimator_rig):
    # The first sample starts the filters anyway: the reset is used up by it, and the
    # second sample must not start them again.
    r = estimator_rig()
    assert r.node._on_reset(Trigger.Request(), Trigger.Response()).success
    core = r.core()
    for k in range(5):
        assert r.feed(k) == pytest.approx(core_update(core, k, DT), rel=1e-12, abs=1e-12)
    assert r.node.restarts == 0


def test_with_a_start_blend_a_large_initial_error_starts_and_the_widened_bound_is_published(
        rig):
    # The default's blend from the measured state: the law's e(0) is 0 whatever y_d is.
    r = rig(reference_blend='nonic', bound_widening='saturation')
    widened = Capture(r.node, 'widened_bound').messages
    r.run(5, q=1.5)
    assert r.node.state == 'controlling' and r.node.faults == 0
    assert len(r.errors) == 5 and abs(r.errors[0].data) < 1e-12
    # rho_w is published with rho every step and never below it.
    assert len(widened) == len(r.bounds) == 5
    assert all(w.data >= b.data for w, b in zip(widened, r.bounds))


def test_a_lock_recovery_shows_on_diagnostics_and_each_transition_is_logged_once(rig,
                                                                                 monkeypatch):
    r = rig()
    r.run(5)
    ctl = r.node.controller
    # The core's lock detection (tested in test_core_closed_loop) says "lock" once.
    answers = iter([True])
    monkeypatch.setattr(ctl, '_locked', lambda dt: next(answers, False))
    logged = []
    logger = r.node.get_logger()
    fake = types.SimpleNamespace(
        warning=lambda m: logged.append(('warning', m)), info=lambda m: logged.append(('info', m)),
        error=logger.error, debug=logger.debug)
    monkeypatch.setattr(r.node, 'get_logger', lambda: fake)
    r.step()
    assert ctl.recovering
    r.run(5)  # the joint is at rest: calm, but not yet for calm_time
    level, message, values = r.status()
    assert level == WARN and message.startswith('lock recovery')
    assert values['recovering'] == 'true' and values['lock_recoveries'] == '1'
    # The hold's torque meanwhile, within its own limit.
    hold_limit = ctl.params.hold_torque_limit
    assert all(abs(m.data) <= hold_limit for m in r.torques[-5:])
    r.until(lambda: not ctl.recovering)
    r.run(3)
    level, message, values = r.status()
    assert values['recovering'] == 'false' and values['lock_recoveries'] == '1'
    assert not message.startswith('lock recovery')
    recovery = [(kind, m) for kind, m in logged if 'lock recovery' in m]
    assert [kind for kind, _ in recovery] == ['warning', 'info'], recovery
