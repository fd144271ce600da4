"""
The free-running plant node integrates the real elapsed time: its tick, driven in-process.

The node is built in this process and its timer callback called directly, with the
monotonic and system clocks it reads replaced by a fake pair (monkeypatch) and the command
subscription by an inbox: irregular ticks, a command arriving mid-interval, a 2.3 s stall
with the command timing out inside it. The state is compared with an independent DOP853
solution of Eq.(1) under the torque the node should have held; no processes, no timing.
"""

import math

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from scipy.integrate import solve_ivp
from std_msgs.msg import Float64

from fj_control.ros import plant_node
from fj_control.ros.plant_node import PlantNode
from fj_control.sim import actuator as actuator_module
from fj_control.sim.disturbances import DisturbanceParams
from fj_control.sim.plant import FlexibleJointPlant, PlantParams

MS = 1_000_000
#: Smooth dynamics (no Coulomb friction): RK4 at h <= 0.25 ms is good to ~1e-11 here.
SMOOTH = dict(link_coulomb=0.0, motor_coulomb=0.0, link_viscous=0.05, motor_viscous=0.02)


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


class _Clocks:
    """A monotonic and a system clock that advance together, in ns."""

    def __init__(self):
        self.mono = 50_000_000_000
        self.wall = 1_765_000_000_000_000_000

    def advance(self, ns):
        self.mono += ns
        self.wall += ns


class _RosNow:
    def __init__(self, clocks):
        self.clocks = clocks

    def now(self):
        return rclpy.time.Time(nanoseconds=self.clocks.wall)


@pytest.fixture
def node(ros, monkeypatch, request):
    params = dict(SMOOTH, command_timeout=0.5, **getattr(request, 'param', {}))
    n = PlantNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    clocks = _Clocks()
    monkeypatch.setattr(plant_node, 'monotonic_ns', lambda: clocks.mono)
    monkeypatch.setattr(plant_node, 'time_ns', lambda: clocks.wall)
    n.get_clock = lambda: _RosNow(clocks)
    n.inbox = []
    n.mode.poll.take = lambda: n.inbox.pop() if n.inbox else None
    n.published = []
    n.js_pub.publish = n.published.append
    n.truth.pub.publish = lambda msg: None
    n.clocks = clocks
    yield n
    n.destroy_node()


def _run(node, intervals):
    """Tick after each ``(length ns, [(arrival offset ns, command)])``; return the changes."""
    node.mode.tick()  # the first sample: nothing to integrate yet
    t = 0
    changes = []
    for length, arrivals in intervals:
        for offset, value in arrivals:
            # Received `offset` into the interval; taken (the newest only) at its end.
            node.inbox = [(Float64(data=value), node.clocks.wall + offset)]
            changes.append((t + offset, value))
        node.clocks.advance(length)
        t += length
        node.mode.tick()
    return changes, t


def _torque(changes, timeout_ns):
    """Return the torque the node should hold (each command from its arrival, 0 once stale)."""
    def torque(t_ns):
        value = 0.0
        for at, u in changes:
            if at <= t_ns:
                value = u if t_ns - at <= timeout_ns else 0.0
        return value
    edges = sorted({at for at, _ in changes} | {at + timeout_ns for at, _ in changes})
    return torque, edges


def _reference(params, torque, edges, end_ns):
    plant = FlexibleJointPlant(params, DisturbanceParams(), DisturbanceParams())
    x = list(plant.state)
    cuts = [0, *[e for e in edges if 0 < e < end_ns], end_ns]
    for a, b in zip(cuts, cuts[1:]):
        tau = torque((a + b) // 2)
        sol = solve_ivp(lambda t, y, u=tau: plant.dynamics(t, tuple(y), u), (a * 1e-9, b * 1e-9),
                        x, method='DOP853', rtol=1e-12, atol=1e-13, max_step=1e-3)
        x = sol.y[:, -1]
    return np.array(x)


INTERVALS = [(MS, []), (MS, [(400_000, 2.0)]), (300_000, []), (1_700_000, [(250_000, -1.0)]),
             (7_500_000, [(6_000_000, 3.0)]),
             (2_300 * MS, [(100_000, 1.5)]),  # a stall; the command goes stale inside it
             (MS, [(500_000, -0.5)]), (999_000, []), (MS, [])]


def test_ticks_integrate_the_elapsed_time_with_the_torque_held_piecewise(node, monkeypatch):
    calls = []
    real = actuator_module.integrate

    def spy(fun, t, y, dt, u, substeps=1):
        calls.append((dt, substeps))
        return real(fun, t, y, dt, u, substeps)
    monkeypatch.setattr(actuator_module, 'integrate', spy)
    changes, end = _run(node, INTERVALS)
    timeout = int(0.5e9)
    torque, edges = _torque(changes, timeout)
    expected = _reference(PlantParams(**SMOOTH), torque, edges, end)
    # RK4 with h <= 0.25 ms over 2.3 s of a smooth 16.6 rad/s system: ~1e-11 (the reference
    # ~1e-12). Whole periods instead of the elapsed time, or a command acting from the
    # tick instead of its arrival, put the state off by 1e-6 or more.
    np.testing.assert_allclose(node.plant.state, expected, rtol=0, atol=1e-9)
    assert node.plant.time == pytest.approx(end * 1e-9, rel=1e-15)
    # Bounded chunks: no integrate call spans more than a period, no RK4 step more than a
    # period / substeps; the stall alone took 2,300 chunks or more.
    period, substeps = 1e-3, node.plant.params.substeps
    assert all(dt <= period * (1 + 1e-12) and dt / n <= period / substeps * (1 + 1e-12)
               for dt, n in calls)
    assert len(calls) >= 2300
    # Stamps are the clock at each tick: their intervals are the elapsed times, except that
    # the tick 0.3 ms after a sample (under half a period) published nothing and its time
    # went into the next sample's interval.
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in node.published]
    lengths = [length for length, _ in INTERVALS]
    assert np.diff(stamps).tolist() == [*lengths[:2], lengths[2] + lengths[3], *lengths[4:]]
    # The effort of the sample after the command arrived 0.4 ms into a 1 ms interval: the
    # mean torque over it, 0 for 0.4 ms, then 2.0.
    assert node.published[2].effort[1] == pytest.approx(0.6 * 2.0, rel=1e-12)
    # the 2.3 s interval (> 10 periods)
    assert node.mode.overruns == 1 and node.mode.behind_s == 0.0


def test_a_stall_beyond_the_integration_limit_falls_behind_the_clock(node, monkeypatch):
    monkeypatch.setattr(plant_node, 'MAX_INTEGRATE_S', 0.05)
    _run(node, [(MS, []), (200 * MS, [])])
    assert node.plant.time == pytest.approx(0.051, rel=1e-12)
    assert node.mode.behind_s == pytest.approx(0.15, rel=1e-12)


@pytest.mark.parametrize('node', [{'sensors.velocity': 'backward_difference',
                                   'actuator.time_constant': 0.004}], indirect=True)
def test_the_node_applies_the_actuator_and_the_sensor_model(node):
    _run(node, [(MS, [(0, 4.0)]), (3 * MS, [])])
    first, second, third = node.published
    # The velocity is the difference of the reported positions over the real interval.
    assert third.velocity[0] == pytest.approx(
        (third.position[0] - second.position[0]) / 3e-3, rel=1e-12)
    assert second.velocity[1] == pytest.approx(
        (second.position[1] - first.position[1]) / 1e-3, rel=1e-12)
    # The first-order actuator: the mean of 4 (1 - exp(-t/T)) over [1 ms, 4 ms].
    tc = 0.004
    mean = 4.0 * (1 - tc / 3e-3 * (math.exp(-1e-3 / tc) - math.exp(-4e-3 / tc)))
    assert third.effort[1] == pytest.approx(mean, rel=1e-12)
