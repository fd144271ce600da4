"""
The closed loop offline (fj_control.sim.offline): the key requirements, 10 s runs.

- config/default.yaml keeps |e| < rho at every sample for y_d = sin 2t and for the 0.5 rad step
  (e: the error to the reference the law tracks, the blend from the measured state, which is
  y_d itself from T1 on), with max |e| after T1 <= rho_inf / 4, and does not diverge;
- config/paper.yaml (the paper's literal parameters) loses the bound early in both scenarios,
  with and without its 100 N m torque clamp, and diverges;
- started consistently with the reference, the default has no start-up torque spike, while the
  paper's x_f(0) = 0 style start of the differentiators ('zero') has one; started from rest,
  the law's error starts at 0 and the start-up torque is what the blended reference needs,
  not the kilonewton-metres the same start asks for without the blend;
- a 50 ms stall of the controller in the start transient (the wall-clock physics going on
  with the torque held) is re-entered: the error is inside rho_inf again by T1 after it;
- a re-activation (the hold, then a reset from the measurement) near the reference peaks
  within 1.5x the steady state, one behind a moving sin 2t at several times it;
- a 20 N m link pulse that locks the law into a saturated whirl (shown without the recovery)
  is held until the joint is calm and re-entered over a blend scaled to the distance: back
  inside rho_inf of y_d, never half a turn from it.
"""

import dataclasses
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from fj_control.config.schema import closed_loop
from fj_control.core.metrics import run_metrics
from fj_control.core.performance import Eftpf
from fj_control.sim.offline import ClosedLoop
from fj_control.sim.timing import TimingModel, TimingParams

CONFIG = Path(__file__).resolve().parents[1] / 'config'
DEFAULT = str(CONFIG / 'default.yaml')
PAPER = str(CONFIG / 'paper.yaml')
STEP = str(CONFIG / 'scenario_step.yaml')
SCENARIOS = {'sine': (), 'step': (STEP,)}
UNCLAMPED = ('controller.torque_limit:=1e9',)


@cache
def simulate(files, overrides=(), duration=10.0):
    """Run one configuration once for the whole module (runs are deterministic)."""
    return closed_loop(list(files), list(overrides)).run(duration)


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_default_holds_the_bound_and_converges(scenario):
    run = simulate((DEFAULT, *SCENARIOS[scenario]))
    s = run.signals
    assert s['time'][-1] == pytest.approx(10.0)
    # The bound at every sample, checked on the raw signals and by the metrics module.
    assert np.all(np.abs(s['error']) < s['bound'])
    m = run_metrics(run)
    assert m['bound_held'] is True and m['bound_violation_samples'] == 0
    # The requirement: a quarter of rho_inf after T1, the margin the robustness matrix uses
    # up (observed 3.5e-3 sine, 1.5e-3 step: the default trades the 3e-5 of the earlier,
    # noise- and delay-intolerant default for docs/hardware.md's matrix).
    assert m['max_abs_error_after_T1'] <= 0.25 * 0.02
    assert m['diverged'] is False
    assert np.all(np.isfinite(s['torque_command']))
    # From T1 on the law tracks y_d itself: the blend is over, exactly.
    after = s['time'] >= run.settling_time
    assert np.array_equal(s['blended_reference'][after], s['reference'][after])


# EFTPF of both configurations: rho(t) = 0.98 (1 - t/0.5)^4 + 0.02.
RHO = Eftpf(1.0, 0.02, 0.5, 2.0)
# With the 100 N m clamp the command is pinned at +-100 N m from the start (asserted below):
# the error is then a saturated oscillation of about 0.1 rad, which the controller cannot
# shrink, and the bound is lost when rho(t) falls to that amplitude. Allowing a factor 1.5
# either way on the amplitude, rho(t_exit) in [0.07, 0.15] rad, i.e. t_exit in [0.198, 0.262] s.
CLAMPED_WINDOW = (0.198, 0.262)
# Without the clamp the loop is linearly unstable once rho is small (test_core_stability:
# spectral radius > 1 at rho_inf, growth rate sigma = 30 1/s there) and the error grows by e
# every 1/sigma = 0.033 s until it crosses the shrinking bound. NOTES.md's independent
# implementation found 0.37 s; implementations that differ in what the paper leaves open
# shift the size of the seed perturbation, a factor e^1.2 of it shifts the crossing by
# 1.2/sigma = 0.04 s: t_exit in 0.37 +- 0.04 s.
UNCLAMPED_WINDOW = (0.33, 0.41)


@pytest.mark.parametrize('scenario', SCENARIOS)
@pytest.mark.parametrize('clamp', ['100 N m', 'none'])
def test_paper_parameters_lose_the_bound_and_diverge(scenario, clamp):
    overrides = () if clamp == '100 N m' else UNCLAMPED
    run = simulate((PAPER, *SCENARIOS[scenario]), overrides)
    s = run.signals
    m = run_metrics(run)
    exit_time = m['first_bound_exit_time']
    assert exit_time is not None
    assert 0.2 <= exit_time <= 0.45  # NOTES.md's finding, for both scenarios
    if clamp == '100 N m':
        lo, hi = CLAMPED_WINDOW
        window = (s['time'] >= 0.1) & (s['time'] < 0.2)
        saturated = np.abs(s['torque_command'][window]) >= 100.0 * (1 - 1e-12)
        assert saturated.mean() >= 0.8  # the premise of the window (observed ~0.9)
        assert RHO.evaluate(hi)[0] == pytest.approx(0.07, rel=0.02)
        assert RHO.evaluate(lo)[0] == pytest.approx(0.15, rel=0.02)
    else:
        lo, hi = UNCLAMPED_WINDOW
    assert lo <= exit_time <= hi
    # Before the exit the error was inside the bound at every sample.
    before = s['time'] < exit_time
    assert np.all(np.abs(s['error'][before]) < s['bound'][before])
    # And then the loop diverges (|e| > pi or a non-finite value) within the 10 s.
    assert m['diverged'] is True
    assert exit_time < m['divergence_time'] <= 1.0


CONSISTENT = ('plant.initial_link_velocity:=2.0', 'plant.initial_motor_velocity:=2.0')


def test_default_start_has_no_torque_spike():
    """Started on the reference (q' = theta' = 2 = y_d'(0)), the first 0.1 s is not special."""
    run = simulate((DEFAULT,), CONSISTENT)
    s = run.signals
    tau, t = np.abs(s['torque_command']), s['time']
    start_peak = tau[t < 0.1].max()
    steady_peak = tau[(t >= 2.0) & (t <= 10.0)].max()
    # Requirement: no more than ~1.5x the steady-state peak (observed 20 vs 45 N m).
    assert start_peak <= 1.5 * steady_peak
    assert run_metrics(run)['bound_held'] is True
    # Counter-example showing the test can fail: the same start with the differentiators
    # started at v1 = v2 = 0 ('zero'): each sees a step of its input at the first period and
    # answers with ~R^2 lambda(0) dt. Unclamped, so that the spike is not hidden by the limit.
    zero = simulate((DEFAULT,), CONSISTENT + UNCLAMPED
                    + ('controller.differentiator.initialization:=zero',), 0.2)
    z = zero.signals
    zero_peak = np.abs(z['torque_command'][z['time'] < 0.1]).max()
    assert zero_peak >= 1e3 * steady_peak  # orders of magnitude (observed 4.6e3 x)


def test_start_from_rest_is_bumpless():
    """The blend starts at the measured state: e(0) = 0, and no kilonewton-metre start."""
    from fj_control.tools.robustness import torque_need
    for scenario, files in SCENARIOS.items():
        run = simulate((DEFAULT, *files))
        s = run.signals
        assert s['error'][0] == 0.0 < s['bound'][0]  # rho(0) contains e(0) with margin
        tau, t = np.abs(s['torque_command']), s['time']
        need = torque_need(scenario, [DEFAULT, *files])[0]
        # The law adds its feedback and the differentiators' lag to what the reference
        # needs (the inverse dynamics along the blend): observed 23.6 N m against 13.5 for
        # sin 2t, 19.8 against 8.8 for the step; 2.5 x the need bounds both.
        assert tau[t < run.settling_time].max() <= 2.5 * need, scenario
        # Counter-example: the same start with y_d itself (no blend) and no clamp asks for
        # hundreds of N m in the first period (observed 431 / 1081 N m).
        raw = simulate((DEFAULT, *files), ('controller.reference_blend:=none',
                                            'controller.torque_limit:=1e9'), 0.01)
        assert np.abs(raw.signals['torque_command'][0:3]).max() >= 100.0 * max(
            tau[t <= 0.002].max(), 1e-3)


JITTER = ('plant.timing.jitter_median:=0.0005', 'plant.timing.jitter_p99:=0.003',
          'plant.timing.stall_interval:=2.0', 'plant.timing.stall_duration:=0.03')


def test_the_bound_widens_under_saturation_and_returns_to_rho():
    """A stall saturates the command: rho_w widens, is rho again T_r later, bound held."""
    # The widening alone: the saturation here follows the row's 30 ms stalls, and the
    # default's saturation_restart would restart the law 20 ms into it instead.
    loop = closed_loop([DEFAULT], [*JITTER, 'controller.saturation_restart:=0.0'])
    run = loop.run(6.0)
    s = run.signals
    t, rho, wide = s['time'], s['bound'], s['widened_bound']
    widened = wide > rho * (1.0 + 1e-12)
    assert widened.any()  # the premise: some saturation threatened the bound
    assert np.all(wide >= rho)
    p = loop.controller.params
    # Every widening is over at most T_r after it began returning: the last widened sample
    # of each episode is followed by rho_w == rho (the EFTPF-shaped return is exact).
    ends = np.nonzero(widened[:-1] & ~widened[1:])[0]
    assert ends.size >= 1
    for i in ends:
        assert wide[i + 1] == rho[i + 1]
    starts = np.nonzero(~widened[:-1] & widened[1:])[0] + 1
    longest = max(t[e] - t[b] for b, e in zip(starts, ends))
    # Growth while saturated plus the return: well within a second here.
    assert longest <= p.widening_return_time + 0.5
    assert run_metrics(run)['bound_held'] is True


def _one_stall(start: float, duration: float, delay: float = 0.002):
    """
    Return a schedule: a fixed command delay and one controller stall [start, start + duration).

    No sample in the stall is answered and the physics goes on with the torque held; the
    first sample after it is answered again (:class:`fj_control.sim.timing.TimingModel`'s
    Poisson stalls answer the stall's newest sample at its end instead: one stall cannot be
    placed with it).
    """
    def schedule(n, period_ns):
        s = TimingModel(TimingParams(delay=delay)).schedule(n, period_ns)
        first = int(round(start * 1e9)) // period_ns
        end = int(round((start + duration) * 1e9)) // period_ns
        answered, apply_ns = s.answered.copy(), s.apply_ns.copy()
        answered[first:end] = False
        apply_ns[first:end] = -1
        return dataclasses.replace(s, answered=answered, apply_ns=apply_ns,
                                   stalls_ns=np.array([[first * period_ns, end * period_ns]]))
    return schedule


#: Stall starts in the start transient where, without saturation_restart, the default locks
#: into a saturated oscillation it never leaves (|e| about 0.9 rad, the command at +-100 N m
#: 99 % of the time; 9 of 45 starts from 0.30 s to 0.74 s in 10 ms steps do, checked).
STALLS_INTO_OSCILLATION = (0.31, 0.42, 0.44, 0.49)


@pytest.mark.parametrize('start', STALLS_INTO_OSCILLATION)
def test_a_stall_in_the_start_transient_is_re_entered(start):
    duration = 0.05
    groups = closed_loop([DEFAULT]).groups
    loop = ClosedLoop(groups, schedule=_one_stall(start, duration))
    run = loop.run(2.0)
    s = run.signals
    t, tau = s['time'], s['torque_command']
    e = np.abs(s['link_angle'] - s['reference'])  # the user's error, to y_d itself
    ctl = loop.controller
    limit, rho_inf = ctl.params.torque_limit, ctl.performance_params.final_bound
    # The stall's kick saturated the command for longer than saturation_restart: the law
    # restarted from the measured state (and only for that reason) ...
    assert ctl.saturation_restarts >= 1 and ctl.restarts == ctl.saturation_restarts
    # ... and T1 after the stall (the restart comes within 0.1 s of its end, rho then takes
    # T1 = 0.5 s to close) the error is inside rho_inf and the command off the limit.
    late = t >= start + duration + 0.6
    assert e[late].max() < rho_inf, e[late].max()
    assert np.abs(tau[late]).max() < 0.5 * limit


def _reactivation_peaks(files, off_s, at_s=3.0):
    """
    Run the default to ``at_s``, hold (the fault reaction) for ``off_s``, re-activate.

    What a deactivation and activation do to the core (fj_control.ros.controller_node): the
    hold engaged on the last sample, then ``reset`` from the measurement, a bumpless start.
    Return (steady peak |tau| over [1 s, at_s), peak |tau| within T1 of the re-activation).
    """
    loop = closed_loop([DEFAULT, *files])
    plant, sensors, est, traj, ctl = (loop.plant, loop.sensors, loop.estimator,
                                      loop.trajectory, loop.controller)
    t1 = ctl.performance.settling_time
    n = int(round((at_s + off_s + t1 + 0.5) / loop.dt))
    times, torques = np.empty(n), np.empty(n)
    held = restarted = False
    for k in range(n):
        t = k * loop.dt
        meas = sensors.measure(plant.state, loop.dt)
        ref = traj.evaluate(t)
        estimate = est.step(dt=loop.dt, measurement=meas, applied_torque=plant.applied_torque)
        if at_s <= t < at_s + off_s:
            if not held:
                ctl.fault_reaction.engage(meas, estimate)
                held = True
            tau = ctl.fault_reaction.torque(meas)
        else:
            if held and not restarted:
                ctl.reset(meas)
                restarted, on = True, t
            tau = ctl.step(t=t, dt=loop.dt, measurement=meas, reference=ref,
                           disturbance=estimate)
        times[k], torques[k] = t, abs(tau)
        plant.step(tau, loop.dt)
    steady = torques[(times >= 1.0) & (times < at_s)].max()
    return steady, torques[(times >= on) & (times < on + t1)].max()


@pytest.mark.parametrize('scenario, off_s', [('step', 0.5), ('step', 0.02), ('sine', 0.002)])
def test_a_re_activation_near_the_reference_costs_no_more_than_the_steady_state(scenario,
                                                                                 off_s):
    # Requirement (issue 13): a re-activation after a fault without a torque jump, its peak
    # within 1.5x the steady peak. Met where the joint is near y_d when control resumes (a
    # held set point, or a fault of a couple of periods); on sin 2t after a longer fault the
    # held joint is behind a moving y_d, and catching up within T1 costs what the start from
    # rest costs (docs/graph.md, "Lifecycle").
    steady, peak = _reactivation_peaks(SCENARIOS[scenario], off_s)
    assert peak <= 1.5 * steady, (steady, peak)


def test_a_re_activation_behind_a_moving_reference_costs_more():
    # The other side of the previous test, so that it cannot pass for a trivial reason
    # (a re-activation that never happens, a peak window that misses it).
    steady, peak = _reactivation_peaks(SCENARIOS['sine'], 0.1)
    assert peak > 3.0 * steady, (steady, peak)


# -- lock recovery (docs/hardware.md, "Lock recovery") ------------------------------------------

#: A 50 ms link torque pulse of 20 N m at 3 s: what locked the earlier default into a
#: saturated whirl for the rest of the run.
PULSE = ('plant.link_disturbance.step_times:=[3.0, 3.05]',
         'plant.link_disturbance.step_values:=[20.0, -20.0]')


@cache
def _pulse_run(scenario, recovery):
    """
    8 s of the default with the pulse.

    Return per sample (t, q - y_d, tau, q', theta', recovering before the step), the
    re-entries as (|q - y_d| at the re-entry, the duration of the blend that followed), and
    the controller.
    """
    loop = closed_loop([DEFAULT, *SCENARIOS[scenario]],
                       [*PULSE, f'controller.lock_recovery:={recovery}'])
    plant, sensors, est, traj, ctl = (loop.plant, loop.sensors, loop.estimator,
                                      loop.trajectory, loop.controller)
    rows, entries, distance = [], [], None
    for k in range(int(round(8.0 / loop.dt))):
        t = k * loop.dt
        meas = sensors.measure(plant.state, loop.dt)
        ref = traj.evaluate(t)
        estimate = est.step(dt=loop.dt, measurement=meas, applied_torque=plant.applied_torque)
        was = ctl.recovering
        tau = ctl.step(t=t, dt=loop.dt, measurement=meas, reference=ref, disturbance=estimate)
        if distance is not None:  # the step after the re-entry starts its blend
            entries.append((distance, ctl.blend.current_duration))
            distance = None
        if was and not ctl.recovering:
            distance = abs(meas.link_angle - ref.position)
        rows.append((t, meas.link_angle - ref.position, tau, meas.link_velocity,
                     meas.motor_velocity, was))
        plant.step(tau, loop.dt)
    return np.array(rows), entries, ctl


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_a_pulse_that_locks_the_law_is_held_and_re_entered(scenario):
    rows, entries, ctl = _pulse_run(scenario, 'hold')
    t, error, tau = rows[:, 0], rows[:, 1], rows[:, 2]
    assert ctl.lock_recoveries >= 1 and entries
    # Bounded: the joint stays within half a turn of y_d, the torque within its limit.
    assert np.all(np.abs(error) < np.pi)
    assert np.all(np.abs(tau) <= ctl.params.torque_limit)
    # And back: inside rho_inf of y_d over the last second.
    assert np.all(np.abs(error[t >= 7.0]) < ctl.performance_params.final_bound)
    # While recovering the command is the hold's, within its own limit.
    recovering = rows[:, 5].astype(bool)
    assert recovering.any()
    assert np.all(np.abs(tau[recovering]) <= ctl.params.hold_torque_limit)


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_without_the_recovery_the_same_pulse_locks_the_law(scenario):
    # The other side of the previous test: the pulse does lock the law, and nothing else
    # brings it back (restarts and the widened bound keep the law's own error small while
    # the link turns over).
    rows, _, ctl = _pulse_run(scenario, 'none')
    t, error, tau = rows[:, 0], rows[:, 1], rows[:, 2]
    assert ctl.lock_recoveries == 0
    assert np.max(np.abs(error)) > np.pi
    assert np.mean(np.abs(tau[t >= 7.0]) >= ctl.params.torque_limit) > 0.5


def test_the_re_entry_waits_for_calm_and_blends_over_a_time_scaled_to_the_distance():
    rows, entries, ctl = _pulse_run('step', 'hold')
    p = ctl.params
    recovering = rows[:, 5].astype(bool)
    ends = np.nonzero(recovering[:-1] & ~recovering[1:])[0]  # last recovering sample
    assert ends.size == len(entries)
    for end, (distance, duration) in zip(ends, entries):
        # calm_time of calm samples (both velocities below their limits) before the re-entry
        calm = rows[end - int(round(p.calm_time / 0.001)) + 1:end + 1]
        assert np.all(np.abs(calm[:, 3]) < p.calm_link_velocity)
        assert np.all(np.abs(calm[:, 4]) < p.calm_motor_velocity)
        expected = p.blend_time * max(1.0, np.sqrt(distance / p.recovery_distance))
        assert duration == pytest.approx(expected, rel=1e-12)
