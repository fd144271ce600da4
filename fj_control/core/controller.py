"""
Prescribed-performance backstepping controller, Eq.(25)-(43) (M1-M3), and the PD baseline M4.

One control period, in this order (the discrete-time semantics of the README):

1. e = x1 - y_d, (rho, rho_dot) = performance(t - t_start)
2. Eq.(25), (26): eps1 = atanh(e/rho), Gamma = rho / (rho^2 - e^2)
3. Eq.(29): lambda1 = y_d' + e rho_dot / rho - k1 eps1 / Gamma;  eps2 = x2 - lambda1
4. differentiator 1 steps on lambda1 -> lambda1_dot_hat
5. Eq.(33): lambda2 = (delta1_hat + I_m lambda1_dot_hat - k2 eps2 - eps1 Gamma + K_m x1) / K_m;
   eps3 = x3 - lambda2; differentiator 2 -> lambda2_dot_hat
6. Eq.(39): lambda3 = -k3 eps3 + lambda2_dot_hat - K_m eps2;  eps4 = x4 - lambda3;
   differentiator 3 -> lambda3_dot_hat
7. Eq.(43): tau = -K_m (x1 - x3) + J_m lambda3_dot_hat + delta2_hat - k4 eps4 - eps3
   (the dotted delta2 printed in Eq.(43) is the estimate delta2_hat)
8. tau is limited to +-torque_limit.

On the first period each differentiator starts on its input (see ``differentiators``).
Outside the bound (|e| >= rho) Eq.(25) is undefined: the normalised error e/rho is limited
to +-``max_error_ratio`` there, which keeps eps1 and Gamma finite with the sign that pushes
the error back; such periods are counted in ``bound_violations``. What happens next is
``bound_exit``: ``clamp`` (the paper's law, literally) goes on with the clamped error on the
same rho(t); ``restart`` restarts the performance function and the differentiators from the
next period (t = 0 of rho again, as after a reset: the prescribed transient is re-entered
from rho(0), which holds the error again if |e| < rho(0)), counted in ``restarts``. With the
clamp alone the loop does not come back here: the gains at rho_inf with the error clamped at
the bound saturate the torque and the error grows (a 50 ms, 60 N m pulse at t = 3 s on the
default: |e| to 700 rad); restarted, the same pulse leaves the bound for one period and the
error is back at 3.3e-5 rad within 2 s.

A lock (``lock_recovery``: the command at the limit for ``lock_fraction`` of the last
``lock_window`` with |e| >= rho, the state of a shock or of a start the plant cannot follow)
is left through the hold reaction until the joint is calm and a re-entry from the measured
state over a blend scaled to the distance to y_d (docs/hardware.md, "Lock recovery"); while
``recovering`` the step returns the hold's torque and does not run the law.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math

from fj_control.core.blend import ReferenceBlend
from fj_control.core.differentiators import DifferentiatorParams, make_differentiator
from fj_control.core.estimator import NominalModel
from fj_control.core.hold import HoldReaction, ZeroReaction
from fj_control.core.params import param, ParamsError
from fj_control.core.performance import make_performance, PerformanceFunction, PerformanceParams
from fj_control.core.saturation import WidenedBound
from fj_control.core.signals import DisturbanceEstimate, JointMeasurement, Reference


@dataclass(frozen=True)
class ControllerParams:
    """Gains and limits of the controller node (performance/differentiator: own groups)."""

    method: str = param('ppc', 'ppc: prescribed-performance backstepping (M1-M3, the '
                        'performance function picks which); pd: the PD baseline M4',
                        choices=('ppc', 'pd'))
    k1: float = param(1.0, 'k1 > 0: gain of Eq.(29), 1/s (paper: 2)', low=0.0, open_low=True)
    k2: float = param(10.0, 'k2 > 1: gain of Eq.(33) (stability needs k2 > 1, Eq.59; '
                      'paper: 5)',
                      low=0.0, open_low=True)
    k3: float = param(1.5, 'k3 > 1/2: gain of Eq.(39) (paper: 15)', low=0.0, open_low=True)
    k4: float = param(6.0, 'k4 > 1: gain of Eq.(43) (paper: 10)', low=0.0, open_low=True)
    torque_limit: float = param(100.0, 'motor torque limit, N m (the command is clamped)',
                                low=0.0, open_low=True)
    max_error_ratio: float = param(0.999999, 'limit of |e|/rho used in Eq.(25) when the error '
                                   'reaches the bound', low=0.5, high=1.0, open_low=True)
    bound_exit: str = param('restart', 'after a period with |e| >= rho: restart (rho and the '
                            'differentiators from t = 0 again, the error inside rho(0) again) '
                            'or clamp (go on with e/rho clamped: the paper literally)',
                            choices=('restart', 'clamp'))
    saturation_restart: float = param(0.02, 'with bound_exit restart: after a stall (a '
                                      'sample interval > stall_gap), this long of '
                                      'uninterrupted torque saturation restarts the law from '
                                      'the measured state as a bound exit does, s; 0: never',
                                      low=0.0)
    stall_gap: float = param(0.01, 'a sample interval longer than this is a stall (the joint '
                             'ran open-loop on the held torque): it arms saturation_restart, '
                             's', low=0.0, open_low=True)
    stall_recovery_time: float = param(1.0, 'saturation_restart stays armed after a stall '
                                       'until the command has been off the limit this long, '
                                       's', low=0.0, open_low=True)
    coupling: str = param('normalised', 'the eps1-eps2 coupling term of Eq.(33): paper (eps1 '
                          'Gamma, from V1 = eps1^2/2: a link stiffness ~ 1/rho^2) or '
                          'normalised (kappa rho^2 Gamma eps1, from V1 = kappa rho^2 eps1^2/2: '
                          '~ kappa e, a stiffness independent of rho)',
                          choices=('paper', 'normalised'))
    coupling_stiffness: float = param(400.0, 'kappa, N m/rad: with coupling normalised, the '
                                      'eps1-eps2 term of Eq.(33) is kappa rho^2 Gamma eps1 '
                                      '(~ kappa e: a link stiffness kappa at any rho)',
                                      low=0.0, open_low=True)
    motor_coupling: float = param(0.1, 'c2 > 0: weight of the K_m eps2 cross term of Eq.(39) '
                                  '(paper: 1; any c2 > 0 is the same design with V3 = '
                                  'V2 + eps3^2 / (2 c2))', low=0.0, open_low=True)
    torque_coupling: float = param(0.05, 'c3 > 0: weight of the eps3 cross term of Eq.(43) '
                                   '(paper: 1; V4 = V3 + J_m eps4^2 / (2 c2 c3))', low=0.0,
                                   open_low=True)
    motor_feedforward: float = param(1.0, 'c4 in [0, 1]: share of the motor acceleration '
                                     'feedforward J_m lambda3_dot_hat of Eq.(43) (paper: 1; '
                                     'below 1 the rest is a bounded term that k4 dominates, '
                                     'and the second numerical derivative leaves the torque)',
                                     low=0.0, high=1.0)
    reference_blend: str = param('nonic', 'nonic: the law tracks a reference that starts at '
                                 'the measured position and velocity and blends into y_d '
                                 'within blend_time (core.blend); none: y_d itself',
                                 choices=('nonic', 'none'))
    blend_time: float = param(0.5, 'duration of the reference blend, s (<= the settling '
                              'time T1)', low=0.0, open_low=True)
    reference_jump: float = param(0.005, 'with a blend: a jump of y_d beyond this between '
                                  'samples (against its own rate) starts a new blend from '
                                  'the blended reference, rad (0: never)', low=0.0)
    bound_widening: str = param('saturation', 'saturation: the bound widens while the torque '
                                'saturates and returns to rho after (core.saturation); '
                                'none: the prescribed rho only',
                                choices=('saturation', 'none'))
    widening_rate: float = param(50.0, 'relative growth rate of the widened bound per unit '
                                 'of torque overshoot |tau|/torque_limit - 1, 1/s', low=0.0)
    widening_return_time: float = param(0.5, 'time from the end of a saturation back to the '
                                        'prescribed rho, s', low=0.0, open_low=True)
    widening_max_ratio: float = param(0.9, '|e| / widened bound never exceeds this while the '
                                      'widening is active', low=0.0, high=1.0, open_low=True)
    widening_trigger: float = param(0.5, 'a clamped command widens the bound only while '
                                    '|e| >= this times the bound (< widening_max_ratio)',
                                    low=0.0, high=1.0)
    lock_recovery: str = param('hold', 'after a lasting saturation outside the bound (a '
                               'shock, a model error in the start): hold (the hold reaction '
                               'until the joint is calm, then a bumpless re-entry over a blend '
                               'scaled to the distance, docs/hardware.md "Lock recovery") or '
                               'none', choices=('hold', 'none'))
    lock_window: float = param(0.05, 'the window over which the saturated share of the '
                               'commands is compared with lock_fraction, s', low=0.0,
                               open_low=True)
    lock_fraction: float = param(0.9, 'saturated share of the last lock_window of commands '
                                 'that, with |e| >= rho, starts a lock recovery', low=0.0,
                                 high=1.0, open_low=True)
    calm_link_velocity: float = param(0.2, "lock recovery: the joint is calm once |q'| stays "
                                      'below this, rad/s (with the motor, for calm_time)',
                                      low=0.0, open_low=True)
    calm_motor_velocity: float = param(1.0, "lock recovery: and |theta'| below this, rad/s",
                                       low=0.0, open_low=True)
    calm_time: float = param(0.1, 'lock recovery: calm this long ends the hold, s', low=0.0)
    recovery_distance: float = param(0.5, 'lock recovery: the re-entry blend lasts blend_time '
                                     'x max(1, sqrt(|q - y_d| / this)), rad (the distance the '
                                     'default start handles within blend_time)', low=0.0,
                                     open_low=True)
    start_rates: str = param('measured', 'virtual-control rates on the first sample after a '
                             "(re)start: zero, or measured (lambda1: y_r'', lambda2: x2, "
                             'lambda3: the nominal link acceleration)',
                             choices=('measured', 'zero'))
    restart_limit: int = param(0, 'this many restarts within restart_window is a fault: the '
                               'law gives up and the fault reaction takes over until a reset '
                               '(0: never)', low=0)
    restart_window: float = param(1.0, 'window of restart_limit, s', low=0.0, open_low=True)
    fault_reaction: str = param('hold', 'torque while a fault is latched: hold (collocated '
                                'low-gain PD holding the last link position, with the last '
                                'disturbance estimate as load compensation; core.hold) or '
                                'zero', choices=('hold', 'zero'))
    hold_stiffness: float = param(4.0, 'hold: motor position gain k_p, N m/rad', low=0.0,
                                  open_low=True)
    hold_damping: float = param(2.5, 'hold: motor velocity gain k_d, N m s/rad', low=0.0,
                                open_low=True)
    hold_torque_limit: float = param(20.0, 'hold: torque limit, N m (also limited by '
                                     'torque_limit)', low=0.0, open_low=True)
    kp: float = param(10.0, 'M4 proportional gain, N m/rad', low=0.0)
    kd: float = param(10.0, 'M4 derivative gain, N m s/rad', low=0.0)
    pd_feedback: str = param('motor', 'M4 feedback: motor (collocated theta - y_d) or link '
                             '(q - y_d)', choices=('motor', 'link'))

    def __post_init__(self) -> None:
        # Eq.(59): beta > 0 needs k1 > 0, k2 > 1, k3 > 1/2, k4 > 1.
        if self.method == 'ppc':
            for name, low in (('k2', 1.0), ('k3', 0.5), ('k4', 1.0)):
                if not getattr(self, name) > low:
                    raise ParamsError(f'{name} = {getattr(self, name)}: must be > {low} '
                                      '(stability condition of Eq.(59))')
        if self.max_error_ratio >= 1.0:
            raise ParamsError(f'max_error_ratio = {self.max_error_ratio}: must be < 1 '
                              '(Eq.(25) is infinite at |e| = rho)')
        if not self.widening_trigger < self.widening_max_ratio:
            raise ParamsError(f'widening_trigger = {self.widening_trigger}: must be < '
                              f'widening_max_ratio = {self.widening_max_ratio}')
        if self.widening_max_ratio >= 1.0:
            raise ParamsError(f'widening_max_ratio = {self.widening_max_ratio}: must be < 1 '
                              '(Eq.(25) is infinite at |e| = rho)')


class PrescribedPerformanceController:
    """
    M1-M3 (``method = ppc``) and M4 (``method = pd``) behind one ``step``.

    What a step leaves for the caller to publish or record: ``error`` (the law's e = q - y_r),
    ``reference_error`` (q - y_d, the user's), ``blended_reference`` (y_r, y_r', y_r''),
    ``bound`` (the prescribed rho(t)), ``widened_bound`` (rho_w >= rho, the bound the law
    used), ``transformed_error``, ``virtual_controls`` and their rates, ``saturated``,
    ``outside_bound`` (|e| >= rho_w) and ``outside_prescribed`` (|e| >= rho); the counters
    ``bound_violations``, ``restarts``, ``saturations``, ``saturation_restarts`` (restarts after
    ``saturation_restart`` s of uninterrupted saturation following a stall, also counted in
    ``restarts``), ``reference_jumps`` and ``lock_recoveries`` (``recovering`` while one is
    under way: the hold's torque, ``error`` = q - y_d, ``bound`` = ``widened_bound`` = 0,
    both outside flags set).
    ``fault_reaction`` is the object (:mod:`fj_control.core.hold`) whose ``engage`` and
    ``torque`` give the torque while the node has a fault latched; ``hold`` is the hold
    reaction whichever is configured. ``fault`` is non-empty (the reason) once
    ``restart_limit`` restarts fell within ``restart_window``: from then on ``step`` returns
    the fault reaction's torque, engaged on the last sample before, until :meth:`reset`.
    """

    def __init__(self, model: NominalModel, params: ControllerParams,
                 performance: PerformanceParams, differentiator: DifferentiatorParams,
                 performance_function: PerformanceFunction | None = None):
        self.model = model
        self.params = params
        self.performance_params = performance
        self.differentiator_params = differentiator
        self.performance = performance_function or make_performance(performance)
        settling = make_performance(performance).settling_time
        if params.reference_blend != 'none' and params.blend_time > settling * (1 + 1e-12):
            raise ParamsError(f'blend_time = {params.blend_time}: must be <= the settling time '
                              f'T1 = {settling:g} (after T1 the law tracks y_d itself)')
        self.blend = (ReferenceBlend(params.blend_time) if params.reference_blend != 'none'
                      else None)
        self.widening = (WidenedBound(params.widening_rate, params.widening_return_time,
                                      params.widening_max_ratio,
                                      max(self.performance.evaluate(0.0)[0],
                                          performance.initial_bound),
                                      params.widening_trigger)
                         if params.bound_widening == 'saturation' else None)
        self.hold = HoldReaction(model, params.hold_stiffness, params.hold_damping,
                                 min(params.hold_torque_limit, params.torque_limit))
        self.fault_reaction: HoldReaction | ZeroReaction = (
            self.hold if params.fault_reaction == 'hold' else ZeroReaction())
        self.differentiators = tuple(make_differentiator(differentiator) for _ in range(3))
        self.start_time: float | None = None
        self._phase = 0
        self._lam0 = (0.0, 0.0, 0.0)
        self._rates0 = (0.0, 0.0, 0.0)
        self._start_measurement: JointMeasurement | None = None
        self._last_reference: tuple[float, float, float] | None = None
        self._overshoot = 0.0
        self.bound_violations = 0
        self.restarts = 0
        self.saturations = 0
        self.saturation_restarts = 0
        self._saturated_time = 0.0
        self._after_stall = False
        self._off_limit_time = 0.0
        self.reference_jumps = 0
        self.lock_recoveries = 0
        self._quiet_disturbance: DisturbanceEstimate | None = None
        self.recovering = False
        #: The last lock_window of periods: (dt in ns, saturated), with the sums of both (ns).
        #: Integers and a window, not a filtered float share: a float state of the controller
        #: would be a mode of the loop's linearisation (fj_control.sim.linear finds states by
        #: themselves), one that nothing feeds back.
        self._window: deque[tuple[int, bool]] = deque()
        self._window_sums = [0, 0]
        self._calm_time = 0.0
        self._next_blend_time: float | None = None
        self.error = self.bound = self.widened_bound = self.transformed_error = 0.0
        self.reference_error = 0.0
        self.blended_reference = Reference(0.0, 0.0, 0.0)
        self.virtual_controls = (0.0, 0.0, 0.0)
        self.virtual_control_rates = (0.0, 0.0, 0.0)
        self.saturated = False
        self.outside_bound = False
        self.outside_prescribed = False
        self.fault = ''
        self._restart_times: list[float] = []
        self._now = 0.0
        self._last_measurement: JointMeasurement | None = None
        self._last_disturbance: DisturbanceEstimate | None = None

    def _exit_bound(self) -> None:
        """After a period outside the bound: restart rho(t) if ``bound_exit`` says so."""
        if self.params.bound_exit == 'restart' and self.params.method == 'ppc':
            self._restart()

    def _restart(self) -> None:
        self.restarts += 1
        self.start_time = None
        p = self.params
        if not p.restart_limit:
            return
        now = self._now
        self._restart_times = [t for t in self._restart_times if now - t < p.restart_window]
        self._restart_times.append(now)
        if len(self._restart_times) >= p.restart_limit and not self.fault:
            # Degrade, don't collapse: a law that cannot re-enter its bound gives way to the
            # fault reaction (a stable hold, or zero torque) until someone resets it.
            self.fault = (f'{len(self._restart_times)} restarts in {p.restart_window:g} s: '
                          'the bound could not be re-entered')
            if self._last_measurement is not None and self._last_disturbance is not None:
                self.fault_reaction.engage(self._last_measurement, self._last_disturbance)

    def reset(self, measurement: JointMeasurement | None = None) -> None:
        """
        Restart the controller.

        The next step is t = 0 of the performance function and starts the differentiators
        from their inputs again. With a reference blend, the blended reference starts from
        ``measurement`` (q, q') if given, else from the next step's measurement, so that the
        law's error starts at 0 (a bumpless start).
        """
        self.start_time = None
        self._start_measurement = measurement
        self.fault = ''
        self.recovering = False
        self._clear_window()
        self._next_blend_time = None
        self._restart_times = []
        self.fault_reaction.release()

    def _start(self, t: float, measurement: JointMeasurement, reference: Reference) -> None:
        self.start_time = t
        self._phase = 0
        start = self._start_measurement or measurement
        self._start_measurement = None
        if self.blend is not None:
            self.blend.start(t, start.link_angle, start.link_velocity, reference,
                             duration=self._next_blend_time)
            self._next_blend_time = None
        if self.widening is not None:
            self.widening.reset()
        self._overshoot = 0.0
        self._saturated_time = 0.0

    def _check_jump(self, t: float, reference: Reference) -> None:
        """Start a new blend from the blended reference if y_d jumped since the last step."""
        assert self._last_reference is not None and self.blend is not None
        t0, y0, v0 = self._last_reference
        h = t - t0
        # Trapezoidal prediction from the rates: exact to y_d''' h^3 / 12 (1e-9 rad for
        # sin 2t at 1 kHz, 2e-5 rad across a 30 ms stall), far below any jump worth a blend.
        predicted = y0 + 0.5 * h * (v0 + reference.velocity)
        if abs(reference.position - predicted) > self.params.reference_jump:
            r = self.blended_reference
            self.blend.start(t, r.position + h * (r.velocity + 0.5 * h * r.acceleration),
                             r.velocity + h * r.acceleration, reference)
            self.reference_jumps += 1

    def reference_at(self, t: float, reference: Reference) -> Reference:
        """Return the reference the law tracks at ``t`` for y_d(t) = ``reference`` (pure)."""
        return self.blend.evaluate(t, reference) if self.blend is not None else reference

    def step(self, *, t: float, dt: float, measurement: JointMeasurement,
             reference: Reference, disturbance: DisturbanceEstimate) -> float:
        """
        Compute the motor torque for one control period.

        Parameters
        ----------
        t
            Time of the sample, s (any origin: the first call is t = 0 of rho).
        dt
            Control period, s (:class:`fj_control.core.sampling.Sampler`).
        measurement
            The sampled x1..x4.
        reference
            y_d and y_d' (y_d'' only shapes the blended reference's acceleration, which the
            law does not use).
        disturbance
            delta1_hat, delta2_hat from the estimator.

        Returns
        -------
        float
            Torque command, N m, within +-torque_limit.

        """
        x1, x2, x3, x4 = measurement
        p = self.params
        self._now = t
        # The re-entry rule's arming (docs/hardware.md, "Re-entry after a stall"), on the
        # previous step's saturation.
        if dt > p.stall_gap:
            self._after_stall = True
            self._off_limit_time = 0.0
        elif self._after_stall:
            self._off_limit_time = 0.0 if self.saturated else self._off_limit_time + dt
            if self._off_limit_time > p.stall_recovery_time:
                self._after_stall = False
                self._off_limit_time = 0.0
        if self.fault:
            self.saturated = False
            return self._limit(self.fault_reaction.torque(measurement))
        self._last_measurement, self._last_disturbance = measurement, disturbance
        if self.recovering:
            return self._recover(t, dt, measurement, reference)
        if self.start_time is None:
            self._start(t, measurement, reference)
        elif self.blend is not None and p.reference_jump > 0.0:
            self._check_jump(t, reference)
        self._last_reference = (t, reference.position, reference.velocity)
        self.reference_error = x1 - reference.position
        if self.blend is not None:
            reference = self.blend.evaluate(t, reference)
        self.blended_reference = reference
        reference_rate = reference.velocity
        reference = reference.position
        link_disturbance, motor_disturbance = disturbance
        e = x1 - reference
        self.error = e
        rho, rho_dot = self.performance.evaluate(t - self.start_time)
        self.bound = rho
        self.outside_prescribed = not abs(e) < rho
        if self.widening is not None:
            chi, chi_rate = self.widening.update(t, dt, rho, e, self._overshoot)
            rho += chi
            rho_dot += chi_rate
        self.widened_bound = rho
        ratio = e / rho
        self.outside_bound = not -1.0 < ratio < 1.0
        if self.widening is not None and self.widening.exhausted(self.bound, e):
            self.outside_bound = True
        if self.outside_bound:
            self.bound_violations += 1
        if p.method == 'pd':
            return self._pd(e, x2 - reference_rate, x3 - reference, x4 - reference_rate)
        m = self.model
        km, im, jm = m.stiffness, m.link_inertia, m.motor_inertia
        limit = p.max_error_ratio
        if ratio > limit:
            ratio = limit
        elif ratio < -limit:
            ratio = -limit
        # Eq.(25), (26)
        eps1 = math.atanh(ratio)
        inv_gamma = rho * (1.0 - ratio * ratio)
        gamma = 1.0 / inv_gamma
        self.transformed_error = eps1
        # The eps1-eps2 coupling of Eq.(33) cancels the cross term of dV1/dt. The paper's
        # V1 = eps1^2/2 gives eps1 Gamma ~ e / rho^2: a link stiffness that grows 2500-fold
        # as rho closes to rho_inf = 0.02. V1 = kappa rho^2 eps1^2 / 2 gives kappa rho^2
        # Gamma eps1 ~ kappa e instead (its extra term kappa rho rho' eps1^2 is <= 0 while rho
        # shrinks), with the same barrier: it still grows without bound as |e| -> rho.
        if p.coupling == 'paper':
            coupling = eps1 * gamma
        else:
            coupling = p.coupling_stiffness * eps1 * rho * rho * gamma
        # Eq.(29)
        lam1 = reference_rate + e * rho_dot / rho - p.k1 * inv_gamma * eps1
        eps2 = x2 - lam1
        td1, td2, td3 = self.differentiators
        # Differentiator start (README, "Start-up"): on the first sample the rates are 0
        # (start_rates zero) or what the measured state says they are (measured: a joint
        # already moving is not told to stop); on the second each differentiator starts on
        # the first difference of its input, with the first sample's virtual controls
        # recomputed from the rates now known, so the cascade starts consistent instead of
        # kicking.
        phase = self._phase
        if phase == 2:
            lam1_dot = td1.step(lam1, dt)
        elif phase == 1:
            lam1_dot = (lam1 - self._lam0[0]) / dt
            td1.start(lam1, lam1_dot)
        elif p.start_rates == 'measured':
            # lambda1 ~ y_r' - k1 e: its rate at a start on the measured state (e = e' = 0).
            lam1_dot = self.blended_reference.acceleration
        else:
            lam1_dot = 0.0
        # Eq.(33)
        lam2 = (link_disturbance + im * lam1_dot - p.k2 * eps2 - coupling + km * x1) / km
        eps3 = x3 - lam2
        if phase == 2:
            lam2_dot = td2.step(lam2, dt)
        elif phase == 1:
            lam2_dot = (lam2 - (self._lam0[1] + im * (lam1_dot - self._rates0[0]) / km)) / dt
            td2.start(lam2, lam2_dot)
        elif p.start_rates == 'measured':
            # lambda2 = x1 + (terms that start at rest) / K_m: its rate is x2.
            lam2_dot = x2
        else:
            lam2_dot = 0.0
        # Eq.(39)
        lam3 = -p.k3 * eps3 + lam2_dot - p.motor_coupling * km * eps2
        eps4 = x4 - lam3
        if phase == 2:
            lam3_dot = td3.step(lam3, dt)
        elif phase == 1:
            # lambda3(0) with the rates now known: lambda2(0) moved by I_m lambda1_dot / K_m,
            # which moves eps3(0) the other way, times -k3; and the lambda2 rate itself.
            r1, r2 = lam1_dot - self._rates0[0], lam2_dot - self._rates0[1]
            lam3_dot = (lam3 - (self._lam0[2] + r2 + p.k3 * im * r1 / km)) / dt
            td3.start(lam3, lam3_dot)
        elif p.start_rates == 'measured':
            # lambda3 ~ lambda2_dot ~ x2: its rate is the link acceleration of the nominal
            # model, Eq.(3): (K_m (x3 - x1) - delta1_hat) / I_m.
            lam3_dot = (km * (x3 - x1) - link_disturbance) / im
        else:
            lam3_dot = 0.0
        if phase == 0:
            self._lam0 = (lam1, lam2, lam3)
            self._rates0 = (lam1_dot, lam2_dot, lam3_dot)
            if self.differentiator_params.initialization != 'difference':
                for td, lam in zip(self.differentiators, (lam1, lam2, lam3)):
                    td.reset(lam)
                self._phase = 2
            else:
                self._phase = 1
        elif phase == 1:
            self._phase = 2
        self.virtual_controls = (lam1, lam2, lam3)
        self.virtual_control_rates = (lam1_dot, lam2_dot, lam3_dot)
        # Eq.(43)
        tau = (-km * (x1 - x3) + p.motor_feedforward * jm * lam3_dot + motor_disturbance
               - p.k4 * eps4 - p.torque_coupling * eps3)
        limited = self._limit(tau)
        if not (self.saturated or self.outside_prescribed):
            self._quiet_disturbance = disturbance
        if p.lock_recovery == 'hold' and self._locked(dt):
            # The law saturates outside its bound and does not come back by itself (a
            # shock, a start the plant cannot follow): hold until the joint is calm, then
            # re-enter (docs/hardware.md, "Lock recovery").
            self.lock_recoveries += 1
            self.recovering = True
            self._calm_time = 0.0
            # The load to hold against: the estimate of the last period controlled unsaturated
            # inside rho, not the current one (the estimator follows the whirl of the lock;
            # engaged on it, the hold's set point and feed-forward are off by as much, and the
            # joint travelled more than half a turn in the recovery of a 20 N m pulse).
            self.hold.engage(measurement, self._quiet_disturbance or DisturbanceEstimate(0.0, 0.0))
        elif self.outside_bound:
            self._exit_bound()
        elif not math.isfinite(tau) and p.bound_exit == 'restart':
            # Only non-finite inputs make a non-finite torque, and they may have left the
            # differentiators non-finite: start them afresh from the next finite sample.
            self._restart()
        elif (self.saturated and self._after_stall and p.saturation_restart > 0.0
              and p.bound_exit == 'restart'):
            # After a stall the joint is off the virtual controls by what it did open-loop,
            # and a re-entry that stays at the limit is the start of a saturated oscillation
            # the law does not leave by itself (the widened bound does not stop it): restart
            # from where the joint is, as after a bound exit.
            self._saturated_time += dt
            if self._saturated_time > p.saturation_restart:
                self.saturation_restarts += 1
                self._restart()
        else:
            self._saturated_time = 0.0
        return limited

    def _locked(self, dt: float) -> bool:
        """Add this period to the window; True once its saturated share and |e| >= rho say lock."""
        window, sums = self._window, self._window_sums
        dt_ns = round(dt * 1e9)
        window.append((dt_ns, self.saturated))
        sums[0] += dt_ns
        sums[1] += dt_ns if self.saturated else 0
        span_ns = round(self.params.lock_window * 1e9)
        while len(window) > 1 and sums[0] - window[0][0] >= span_ns:
            old_ns, old_saturated = window.popleft()
            sums[0] -= old_ns
            sums[1] -= old_ns if old_saturated else 0
        return (sums[0] >= span_ns and sums[1] >= self.params.lock_fraction * sums[0]
                and self.outside_prescribed)

    def _clear_window(self) -> None:
        self._window.clear()
        self._window_sums = [0, 0]

    def _recover(self, t: float, dt: float, measurement: JointMeasurement,
                 reference: Reference) -> float:
        """One period of a lock recovery: the hold; once the joint is calm, the re-entry."""
        p = self.params
        x1 = measurement.link_angle
        calm = (abs(measurement.link_velocity) < p.calm_link_velocity
                and abs(measurement.motor_velocity) < p.calm_motor_velocity)
        self._calm_time = self._calm_time + dt if calm else 0.0
        # Telemetry of a period without the law: the error to y_d and a bound of 0 (none in
        # force), so that any reader counts the period as outside.
        self.error = self.reference_error = x1 - reference.position
        self.bound = self.widened_bound = 0.0
        self.blended_reference = reference
        self.outside_bound = self.outside_prescribed = True
        # eps1 has no meaning without the law; 0, not a NaN, in the published rows.
        self.transformed_error = 0.0
        tau = self._limit(self.hold.torque(measurement))
        if self._calm_time >= p.calm_time:
            # Re-enter as a start does, from the measured state, over a blend long enough
            # for the distance: the default start moves recovery_distance within blend_time
            # at a fraction of the limit, and the peak acceleration of the nonic falls with
            # the square of its duration.
            self.recovering = False
            self._clear_window()
            self.hold.release()
            distance = abs(x1 - reference.position)
            self._next_blend_time = p.blend_time * max(
                1.0, math.sqrt(distance / p.recovery_distance))
            self.start_time = None
            self._start_measurement = measurement
        return tau

    def _pd(self, e: float, e_dot: float, e_motor: float, e_motor_dot: float) -> float:
        p = self.params
        if p.pd_feedback == 'motor':
            tau = -p.kp * e_motor - p.kd * e_motor_dot
        else:
            tau = -p.kp * e - p.kd * e_dot
        return self._limit(tau)

    def _limit(self, tau: float) -> float:
        limit = self.params.torque_limit
        if not math.isfinite(tau):
            # Never pass a non-finite torque on; a finite state cannot produce one, so this
            # guards against non-finite inputs that slipped past the node's validation.
            self.saturated = True
            self.saturations += 1
            self._overshoot = 1.0
            return 0.0
        self._overshoot = abs(tau) / limit - 1.0
        self.saturated = not -limit <= tau <= limit
        if self.saturated:
            self.saturations += 1
            return limit if tau > 0.0 else -limit
        return tau
