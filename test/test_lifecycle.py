"""
The managed nodes' lifecycle, in-process: what each state does, driven transition by transition.

The nodes are the real ones, built without ``autostart`` and moved through the lifecycle with
rclpy's ``trigger_*`` (what the ChangeState service calls; the services themselves are
test_nodes_lifecycle's), fed through their handlers on the controller's fake steady clock
(test_nodes_faults's Rig). Facts checked: what each state publishes (nothing unconfigured,
the fault reaction's zero inactive, control only active), that activation restarts the law
from rho(0), that deactivation ends a latched fault, the estimator's restart on activation
against a fresh core estimator, autostart, and, with the node in the loop of the core plant,
a re-activation near y_d peaking within 1.5x the steady state (behind a moving y_d: more
than 3x, as offline).
"""

import math
from pathlib import Path

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
import numpy as np
import pytest
from rclpy.lifecycle import TransitionCallbackReturn
from sensor_msgs.msg import JointState
from test_fuzz_handlers import build, Capture
from test_nodes_faults import (
    core_update,
    estimate,
    EstimatorRig,
    joint_state,
    NOT_JS,
    reference,
    Rig,
    ros,  # noqa: F401 - the module's rclpy fixture
)

from fj_control.config.schema import closed_loop
from fj_control.ros.controller_node import WATCH_FREE_S
from fj_control.ros.endpoints import set_stamp
from fj_control.ros.health import WARN
from fj_control.ros.plant_node import PlantNode
from fj_control.ros.runtime import autostart
from fj_control.ros.trajectory_node import TrajectoryNode

CONFIG = Path(__file__).resolve().parents[1] / 'config'


@pytest.fixture
def rig(ros, monkeypatch):  # noqa: F811 - the imported fixture
    rigs = []

    def make(**params):
        rigs.append(Rig(monkeypatch, autostart=False, **params))
        return rigs[-1]

    yield make
    for r in rigs:
        r.node.destroy_node()


def zeros(messages):
    return all(m.data == 0.0 and math.copysign(1.0, m.data) == 1.0 for m in messages)


def test_controller_states(rig):
    r = rig(fault_reaction='zero')
    node = r.node
    assert (node.lifecycle, node.state) == ('unconfigured', 'unconfigured')
    r.run(20)
    assert not r.torques and node.steps == 0  # unconfigured: nothing at all
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert (node.lifecycle, node.state) == ('inactive', 'inactive')
    r.run(20)
    # Inactive: the fault reaction (here zero) on every joint state and every watchdog tick.
    assert node.steps == 0 and len(r.torques) >= 20 + 20 * 1e-3 / WATCH_FREE_S
    assert zeros(r.torques)
    level, message, values = r.status()
    assert level == WARN and message == 'inactive: not controlling'
    assert values['lifecycle'] == 'inactive'
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    assert (node.lifecycle, node.state) == ('active', 'starting')
    r.step()
    assert node.state == 'controlling' and node.steps == 1
    assert r.bounds[-1].data == r.rho0()  # the law starts at t = 0 of rho
    r.run(150)
    assert node.steps == 151 and r.bounds[-1].data < 0.5 * r.rho0()
    n = len(r.torques)
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert (node.lifecycle, node.state) == ('inactive', 'inactive')
    r.run(10)
    assert node.steps == 151 and zeros(r.torques[n:]) and len(r.torques) > n + 10
    # Re-activation: a restart, from rho(0) again.
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    r.step()
    assert node.state == 'controlling' and r.bounds[-1].data == r.rho0()
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    assert (node.lifecycle, node.state) == ('unconfigured', 'unconfigured')
    n = len(r.torques)
    r.run(20)
    assert len(r.torques) == n  # unconfigured again: nothing
    assert node.transitions == 6


def test_deactivation_ends_a_latched_fault_and_activation_restarts(rig):
    r = rig()
    r.node.start()
    r.run(30)
    r.until(lambda: r.node.state == 'fault', inputs=NOT_JS)
    assert r.node.faults == 1 and r.node.fault_reason
    r.node.trigger_deactivate()
    assert r.node.state == 'inactive' and r.node.fault_reason == '' and r.node.faults == 1
    r.node.trigger_activate()
    # Still no joint states: starting waits for every input to be fresh, no new fault.
    r.run(50, inputs=NOT_JS)
    assert r.node.state == 'starting' and r.node.faults == 1
    r.step()
    assert r.node.state == 'controlling' and r.bounds[-1].data == r.rho0()


def test_a_transition_that_raises_ends_unconfigured(rig, monkeypatch):
    r = rig()
    r.node.trigger_configure()

    def broken():
        raise RuntimeError('broken on purpose')

    monkeypatch.setattr(r.node.mode, 'activate', broken)
    assert r.node.trigger_activate() == TransitionCallbackReturn.ERROR
    assert (r.node.lifecycle, r.node.state) == ('unconfigured', 'unconfigured')
    r.run(5)
    assert not r.torques


def test_lockstep_controller_answers_inactive_steps_with_the_reaction(rig):
    r = rig(lockstep=True, fault_reaction='zero')
    node = r.node
    stamp = 10**9
    for k in range(3):  # unconfigured: the step waits
        for name, msg in (('reference', reference(stamp + k)), ('disturbance_estimate',
                                                                estimate(stamp + k)),
                          ('joint_states', joint_state(stamp + k, q=0.1))):
            r.handle[name](msg)
    assert not r.torques
    node.trigger_configure()
    stamp += 10
    for name, msg in (('reference', reference(stamp)), ('disturbance_estimate',
                                                        estimate(stamp)),
                      ('joint_states', joint_state(stamp, q=0.1))):
        r.handle[name](msg)
    assert len(r.torques) == 1 and zeros(r.torques) and node.steps == 0
    node.trigger_activate()
    stamp += 10
    for name, msg in (('reference', reference(stamp)), ('disturbance_estimate',
                                                        estimate(stamp)),
                      ('joint_states', joint_state(stamp, q=0.1))):
        r.handle[name](msg)
    assert node.steps == 1 and len(r.torques) == 2 and r.torques[-1].data != 0.0


@pytest.fixture
def estimator_rig(ros):  # noqa: F811 - the imported fixture
    rigs = []

    def make(**params):
        rigs.append(EstimatorRig(autostart=False, **params))
        return rigs[-1]

    yield make
    for r in rigs:
        r.node.destroy_node()


def test_estimator_estimates_only_when_active_and_restarts_on_activation(estimator_rig):
    r = estimator_rig()
    for k in range(5):
        r.node._on_joint_state(joint_state(r.base + k * 1_000_000))
    r.node.trigger_configure()
    for k in range(5, 10):
        r.node._on_joint_state(joint_state(r.base + k * 1_000_000))
    assert not r.out and r.node.updates == 0
    r.node.trigger_activate()
    core = r.core()
    for k in range(10, 20):
        assert r.feed(k) == pytest.approx(core_update(core, k, 1e-3), rel=1e-12, abs=1e-12)
    r.node.trigger_deactivate()
    n = len(r.out)
    r.node._on_joint_state(joint_state(r.base + 20 * 1_000_000))
    assert len(r.out) == n
    # Activated again 30 ms later: the filters start afresh from the next sample, as at
    # start-up (not integrated across the pause).
    r.node.trigger_activate()
    fresh = r.core()
    for k in range(50, 55):
        assert r.feed(k) == pytest.approx(core_update(fresh, k, 1e-3), rel=1e-12, abs=1e-12)
    assert r.node.restarts == 0


def test_autostart_starts_the_managed_nodes_that_ask_for_it(ros):  # noqa: F811
    on = build(TrajectoryNode, autostart=True)  # build() has started it already
    off = build(TrajectoryNode, autostart=False)
    plant = build(PlantNode)
    try:
        assert (on.lifecycle, off.lifecycle) == ('active', 'unconfigured')
        assert autostart([on, off, plant]) == []
        assert (on.lifecycle, off.lifecycle) == ('active', 'unconfigured')
        published = Capture(off, 'reference').messages
        off._tick()
        assert not published  # unconfigured: nothing
        assert off.start() and off.lifecycle == 'active'
    finally:
        for n in (on, off, plant):
            n.destroy_node()


def test_a_change_state_request_not_available_now_is_refused_not_raised(rig):
    # rclpy raises out of its own ChangeState callback for an id the state lacks; the node's
    # guard answers success false instead (the service's callback is the guarded one: this
    # pins the mixin's private _service_change_state the guard wraps).
    r = rig()
    serve = r.node._service_change_state.callback
    request = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_ACTIVATE))
    assert serve(request, ChangeState.Response()).success is False
    assert r.node.lifecycle == 'unconfigured'
    request = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
    assert serve(request, ChangeState.Response()).success is True
    assert r.node.lifecycle == 'inactive'
    request = ChangeState.Request(transition=Transition(label='activate'))
    assert serve(request, ChangeState.Response()).success is True
    assert r.node.lifecycle == 'active'


def _hold(node, engaged, now, d1, d2):
    """Return the hold of core.hold's docstring, computed here (engaged q, now th and th')."""
    g = node.params.groups
    ctl, km = g['controller'], g['nominal'].stiffness
    limit = min(ctl.hold_torque_limit, ctl.torque_limit)
    q_h = engaged[0]
    th, thd = now
    tau = (d1 + d2) - ctl.hold_stiffness * (th - (q_h + d1 / km)) - ctl.hold_damping * thd
    return max(-limit, min(limit, tau))


def test_inactive_holds_where_the_joint_was_and_zero_once_stale(rig):
    r = rig()  # the default reaction: hold
    node = r.node
    assert node.params.groups['controller'].fault_reaction == 'hold'
    node.trigger_configure()
    d1, d2 = 1.2, 0.1

    def deliver(q, th, thd):
        r.now += 1e-3
        r.stamp += 10**6
        msg = JointState()
        set_stamp(msg.header, r.stamp)
        msg.name = ['fj_link', 'fj_motor']
        msg.effort = [d1, d2]
        r.handle['disturbance_estimate'](msg)
        r.handle['reference'](reference(r.stamp, q))
        r.handle['joint_states'](joint_state(r.stamp, q=q, th=th, thd=thd))
        return r.torques[-1].data

    # Engaged on the first joint state: held there, against the estimated load.
    first = deliver(0.3, 0.35, 0.2)
    assert first == pytest.approx(_hold(node, (0.3, 0.35), (0.35, 0.2), d1, d2), abs=1e-12)
    assert first != 0.0
    # The joint moves on: pulled back to the first position (the target does not follow).
    later = deliver(0.5, 0.6, -0.4)
    assert later == pytest.approx(_hold(node, (0.3, 0.35), (0.6, -0.4), d1, d2), abs=1e-12)
    # No joint state for longer than input_timeout: the watchdog's ticks command 0.
    n = len(r.torques)
    for _ in range(int(r.timeout / 1e-3) + 10):
        r.now += 1e-3
        node._watch_free()
    assert len(r.torques) > n and r.torques[-1].data == 0.0
    assert zeros(r.torques[-3:])
    # Activated and deactivated: engaged afresh on the joint state then.
    node.trigger_activate()
    for _ in range(20):
        deliver(0.1, 0.12, 0.0)
    assert node.state == 'controlling'
    node.trigger_deactivate()
    assert r.torques[-1].data == pytest.approx(_hold(node, (0.1, 0.12), (0.12, 0.0), d1, d2),
                                               abs=1e-12)


def _closed_loop_through_the_node(r, scenario_files, off_s, at_s=3.0):
    """
    Run the controller node in the loop with the core plant, sensors, estimator, trajectory.

    Every period: the sample's reference, disturbance estimate and joint state go to the
    node's handlers (stamped alike), the torque it publishes drives the plant for the period.
    At ``at_s`` the node is deactivated through its lifecycle (what ChangeState calls), for
    ``off_s``, then activated again. Return (steady peak |tau| over [1 s, at_s), peak |tau|
    within T1 of the re-activation).
    """
    loop = closed_loop(scenario_files)
    plant, sensors, est, traj = loop.plant, loop.sensors, loop.estimator, loop.trajectory
    node = r.node
    node.trigger_configure()
    node.trigger_activate()
    t1 = node.controller.performance.settling_time
    dt = loop.dt
    n = int(round((at_s + off_s + t1 + 0.5) / dt))
    tau, times, torques, on = 0.0, [], [], None
    for k in range(n):
        t = k * dt
        if abs(t - at_s) < dt / 2:
            assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        if abs(t - (at_s + off_s)) < dt / 2:
            assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
            on = t
        r.now += dt
        r.stamp += int(round(dt * 1e9))
        meas = sensors.measure(plant.state, dt)
        d = est.step(dt=dt, measurement=meas, applied_torque=plant.applied_torque)
        y = traj.evaluate(t)
        r.handle['reference'](reference(r.stamp, y.position, y.velocity, y.acceleration))
        e = estimate(r.stamp)
        e.effort = [d.link, d.motor]
        r.handle['disturbance_estimate'](e)
        sent = len(r.torques)
        r.handle['joint_states'](joint_state(r.stamp, meas.link_angle, meas.motor_angle,
                                             meas.link_velocity, meas.motor_velocity,
                                             plant.applied_torque))
        if len(r.torques) > sent:
            tau = r.torques[-1].data
        while r.now >= r.next_watch:
            node._watch_free()
            r.next_watch += WATCH_FREE_S
        times.append(t)
        torques.append(abs(tau))
        plant.step(tau, dt)
    times, torques = np.array(times), np.array(torques)
    steady = torques[(times >= 1.0) & (times < at_s)].max()
    return steady, torques[(times >= on) & (times < on + t1)].max()


@pytest.mark.parametrize('scenario, off_s', [('step', 0.5), ('sine', 0.002)])
def test_a_re_activation_through_the_lifecycle_has_no_torque_jump(rig, scenario, off_s):
    # Issue 13: a re-activation after a fault without a torque jump, its peak within 1.5x
    # the steady peak, through the node's own transitions (deactivate: the fault reaction,
    # the default hold; activate: the bumpless start from the measurement). Near y_d, as
    # test_core_closed_loop's offline version; behind a moving y_d it costs what a start
    # from rest costs (docs/graph.md, "Lifecycle").
    r = rig(reference_blend='nonic', bound_widening='saturation')
    files = [str(CONFIG / 'default.yaml'), *([str(CONFIG / 'scenario_step.yaml')]
                                             if scenario == 'step' else [])]
    steady, peak = _closed_loop_through_the_node(r, files, off_s)
    assert peak <= 1.5 * steady, (steady, peak)


def test_a_re_activation_behind_a_moving_reference_through_the_lifecycle_costs_more(rig):
    # The other side (so that the previous test cannot pass for a trivial reason): held
    # 0.1 s behind sin 2t, catching up within T1 costs several times the steady peak, as
    # offline.
    r = rig(reference_blend='nonic', bound_widening='saturation')
    steady, peak = _closed_loop_through_the_node(r, [str(CONFIG / 'default.yaml')], 0.1)
    assert peak > 3.0 * steady, (steady, peak)
