"""
The blended reference (fj_control.core.blend) and the controller's bumpless (re)start.

Facts checked against independent computations: the nonic smoothstep's boundary derivatives
(exact rationals of its polynomial), the blend's continuity in position and velocity (and
up to the fourth derivative, by finite differences) at both ends, and that the controller's
law sees e(0) = 0 from any measured start.
"""

import math

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
from numpy.polynomial import polynomial as npoly
import pytest

from fj_control.core.blend import ReferenceBlend, smoothstep
from fj_control.core.controller import ControllerParams, PrescribedPerformanceController
from fj_control.core.differentiators import DifferentiatorParams
from fj_control.core.estimator import NominalModel
from fj_control.core.params import ParamsError
from fj_control.core.performance import PerformanceParams
from fj_control.core.signals import DisturbanceEstimate, JointMeasurement, Reference
from fj_control.core.trajectories import Trajectory, TrajectoryParams

NONIC = [0, 0, 0, 0, 0, 126, -420, 540, -315, 70]


def test_smoothstep_is_the_nonic_with_four_zero_derivatives_at_both_ends():
    coeffs = [np.array(NONIC, float)]
    for _ in range(4):
        coeffs.append(npoly.polyder(coeffs[-1]))
    for k in range(1, 5):
        assert npoly.polyval(0.0, coeffs[k]) == 0.0
        assert npoly.polyval(1.0, coeffs[k]) == pytest.approx(0.0, abs=1e-9)
    assert npoly.polyval(1.0, coeffs[0]) == pytest.approx(1.0, abs=1e-12)
    for s in np.linspace(0.0, 1.0, 41):
        b, db, ddb = smoothstep(float(s))
        # Horner in the module against numpy's power basis: a few ulp of terms ~ 500.
        assert b == pytest.approx(npoly.polyval(s, coeffs[0]), abs=1e-12)
        assert db == pytest.approx(npoly.polyval(s, coeffs[1]), abs=1e-11)
        assert ddb == pytest.approx(npoly.polyval(s, coeffs[2]), abs=1e-10)
    assert smoothstep(-0.5) == (0.0, 0.0, 0.0) and smoothstep(1.5) == (1.0, 0.0, 0.0)


def _blended(traj, blend, t):
    return blend.evaluate(t, traj.evaluate(t))


@given(q0=st.floats(-2.0, 2.0), v0=st.floats(-5.0, 5.0), kind=st.sampled_from(['sine', 'step']))
@settings(max_examples=50, deadline=None, database=None)
def test_blend_starts_on_the_measured_state_and_ends_on_y_d(q0, v0, kind):
    traj = Trajectory(TrajectoryParams(kind=kind))
    blend = ReferenceBlend(0.5)
    blend.start(0.0, q0, v0, traj.evaluate(0.0))
    r0 = _blended(traj, blend, 0.0)
    assert r0.position == pytest.approx(q0, abs=1e-12)
    assert r0.velocity == pytest.approx(v0, abs=1e-12)
    # At the end and after: y_d exactly.
    for t in (0.5, 0.7, 3.0):
        assert _blended(traj, blend, t) == traj.evaluate(t)
    assert not blend.active(0.5) and blend.active(0.49)


@pytest.mark.parametrize('kind', ['sine', 'step'])
def test_blend_is_continuous_in_position_velocity_and_acceleration_at_both_ends(kind):
    """
    Across T_b the blended reference joins y_d without a step.

    At t = 0 it starts on the measured (q, q') (previous test); across T_b the jumps of y_r
    and of its first two derivatives over 2 eps are O(eps) (the higher derivatives vanish
    there too: the smoothstep's, first test, times the linear offset).
    """
    traj = Trajectory(TrajectoryParams(kind=kind))
    blend = ReferenceBlend(0.5)
    blend.start(0.0, 0.3, -1.0, traj.evaluate(0.0))
    eps = 1e-7
    before, after = _blended(traj, blend, 0.5 - eps), _blended(traj, blend, 0.5 + eps)
    # The slope of y_d over 2 eps (its derivatives 1..3 are at most 2, 4, 8) plus rounding.
    for a, b, bound in zip(before, after, (2.0, 4.0, 8.0)):
        assert abs(a - b) <= bound * 2 * eps + 1e-9
    # The velocity and acceleration the blend reports are the derivatives of its position.
    for t in (0.05, 0.2, 0.33, 0.45):
        h = 1e-5
        p0, p1, p2 = (_blended(traj, blend, t + k * h).position for k in (-1, 0, 1))
        r = _blended(traj, blend, t)
        assert r.velocity == pytest.approx((p2 - p0) / (2 * h), abs=1e-6)
        assert r.acceleration == pytest.approx((p2 - 2 * p1 + p0) / h ** 2, abs=1e-3)


def _controller(**kwargs):
    params = ControllerParams(**kwargs)
    return PrescribedPerformanceController(NominalModel(), params, PerformanceParams(),
                                           DifferentiatorParams())


@given(q=st.floats(-3.0, 3.0), qd=st.floats(-5.0, 5.0), yd=st.floats(-1.0, 1.0))
@settings(max_examples=50, deadline=None, database=None)
def test_controller_starts_with_zero_error_from_any_measured_state(q, qd, yd):
    """e(0) = 0 < rho(0): a start far from y_d (e.g. 1 rad away) is not refused."""
    ctl = _controller()
    m = JointMeasurement(q, qd, q, qd)
    tau = ctl.step(t=0.0, dt=1e-3, measurement=m, reference=Reference(yd, 0.0),
                   disturbance=DisturbanceEstimate(0.0, 0.0))
    # e(0) = q - (y_d + (q - y_d)): zero up to one rounding of q.
    assert abs(ctl.error) <= 4e-16 * max(1.0, abs(q)) and ctl.bound == 1.0
    assert ctl.reference_error == pytest.approx(q - yd)
    assert math.isfinite(tau) and not ctl.outside_bound


def test_reset_with_a_measurement_starts_the_blend_there():
    ctl = _controller()
    d = DisturbanceEstimate(0.0, 0.0)
    for k in range(5):
        ctl.step(t=k * 1e-3, dt=1e-3, measurement=JointMeasurement(0.0, 0.0, 0.0, 0.0),
                 reference=Reference(0.0, 0.0), disturbance=d)
    ctl.reset(measurement=JointMeasurement(0.4, 1.0, 0.4, 1.0))
    ctl.step(t=1.0, dt=1e-3, measurement=JointMeasurement(0.41, 1.0, 0.41, 1.0),
             reference=Reference(0.0, 0.0), disturbance=d)
    assert ctl.blended_reference.position == pytest.approx(0.4)
    assert ctl.blended_reference.velocity == pytest.approx(1.0)
    assert ctl.error == pytest.approx(0.01) and ctl.bound == 1.0


def test_a_jump_of_y_d_starts_a_new_blend_from_the_blended_reference():
    ctl = _controller()
    d = DisturbanceEstimate(0.0, 0.0)
    m = JointMeasurement(0.0, 0.0, 0.0, 0.0)
    for k in range(1000):
        ctl.step(t=k * 1e-3, dt=1e-3, measurement=m, reference=Reference(0.0, 0.0),
                 disturbance=d)
    assert ctl.reference_jumps == 0
    ctl.step(t=1.0, dt=1e-3, measurement=m, reference=Reference(0.5, 0.0), disturbance=d)
    # The law still sees the old reference: no step of its error, no restart of rho.
    assert ctl.reference_jumps == 1
    assert ctl.blended_reference.position == pytest.approx(0.0, abs=1e-12)
    assert ctl.bound == pytest.approx(0.02)
    for k in range(1, 500):
        ctl.step(t=1.0 + k * 1e-3, dt=1e-3, measurement=m, reference=Reference(0.5, 0.0),
                 disturbance=d)
    # y_d reached at the end of the blend.
    ctl.step(t=1.5, dt=1e-3, measurement=m, reference=Reference(0.5, 0.0), disturbance=d)
    assert ctl.blended_reference.position == 0.5


def test_blend_time_beyond_the_settling_time_is_refused():
    with pytest.raises(ParamsError, match='blend_time = 0.6'):
        _controller(blend_time=0.6)


def test_leaving_the_bound_restarts_rho_and_the_blend_from_the_measured_state():
    ctl = _controller(bound_widening='none')
    d = DisturbanceEstimate(0.0, 0.0)
    m = JointMeasurement(0.0, 0.0, 0.0, 0.0)
    for k in range(600):
        ctl.step(t=k * 1e-3, dt=1e-3, measurement=m, reference=Reference(0.0, 0.0),
                 disturbance=d)
    out = JointMeasurement(0.05, 0.0, 0.05, 0.0)  # 0.05 > rho_inf = 0.02
    ctl.step(t=0.6, dt=1e-3, measurement=out, reference=Reference(0.0, 0.0), disturbance=d)
    assert ctl.outside_bound and ctl.restarts == 1
    ctl.step(t=0.601, dt=1e-3, measurement=out, reference=Reference(0.0, 0.0), disturbance=d)
    assert ctl.bound == 1.0 and ctl.error == 0.0
    assert ctl.blended_reference.position == pytest.approx(0.05)


def test_a_blend_of_its_own_duration_ends_on_y_d_then_and_not_before():
    # A lock recovery's re-entry blends over a duration of its own (core.controller).
    traj = Trajectory(TrajectoryParams(kind='sine'))
    blend = ReferenceBlend(0.5)
    blend.start(0.0, 1.0, 0.0, traj.evaluate(0.0), duration=1.3)
    assert blend.active(1.29) and not blend.active(1.3)
    assert _blended(traj, blend, 1.0).position != pytest.approx(traj.evaluate(1.0).position)
    assert _blended(traj, blend, 1.3) == traj.evaluate(1.3)
    # Continuous at its end: one-sided differences of y_r against y_d's rate there.
    h = 1e-5
    slope = (_blended(traj, blend, 1.3).position - _blended(traj, blend, 1.3 - h).position) / h
    assert slope == pytest.approx(traj.evaluate(1.3).velocity, abs=1e-3)
    # The next start without one has the configured duration again.
    blend.start(2.0, 0.0, 0.0, traj.evaluate(2.0))
    assert blend.current_duration == 0.5
    with pytest.raises(ValueError, match='must be > 0'):
        blend.start(0.0, 0.0, 0.0, traj.evaluate(0.0), duration=0.0)
