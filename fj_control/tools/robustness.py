"""
The robustness matrix: the default configuration over what a real joint does, offline.

Each row changes one thing against ``config/default.yaml`` (actuator, sensors, timing, rate,
plant parameters, disturbances, references) and runs the offline closed loop
(:class:`fj_control.sim.offline.ClosedLoop`, deterministic: every random model is seeded) on
y_d = sin 2t and on the 0.5 rad step, or on the row's own reference. Per run it reports

- **bound held**: |e| < rho(t) at every sample, e the law's error (to the blended reference,
  which is y_d itself from T1 on) and rho the prescribed bound (after a restart rho begins
  again at rho(0): the restarts column says how often that happened);
- **widened**: the peak of the widened bound rho_w where it exceeded rho (the saturation
  auxiliary system, :mod:`fj_control.core.saturation`), and when the error was back inside
  rho for good (the first sample after the last one outside);
- max |e| after T1 (the law's error, to the blended reference) and max |q - y_d| after T1
  (the user's error: after a restart or a lock recovery the law's error is to a new blend
  and says nothing about how far the joint went; a jump of y_d counts in full), peak |tau|,
  RMS tau after T1, the controller's restarts (of which ``saturation_restarts`` after a
  lasting saturation), its lock recoveries, and **diverged** (a non-finite value, or |e| or
  |q - y_d| > pi, :func:`fj_control.core.metrics.compute_metrics`).

:func:`torque_need` is what the reference physically needs: the inverse dynamics of the
Section 5 plant along the reference the law tracks (the blend from rest into y_d included),
plus the bounds of the Coulomb friction and of the external disturbances.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
import math
from pathlib import Path

import numpy as np

from fj_control.config.resources import config_dir
from fj_control.config.schema import closed_loop, load_node
from fj_control.core.blend import ReferenceBlend
from fj_control.core.metrics import compute_metrics
from fj_control.core.trajectories import Trajectory

#: Reference columns: name -> override files on top of the default.
TRAJECTORIES = {'sine': (), 'step': ('scenario_step.yaml',)}
DURATION = 6.0
ENCODER_14_BIT = ('plant.sensors.encoder_counts:=16384',
                  'plant.sensors.velocity:=backward_difference')


@dataclass(frozen=True)
class Row:
    """One row: a name, what it is, its overrides and the references it runs."""

    name: str
    description: str
    overrides: tuple[str, ...] = ()
    trajectories: tuple[str, ...] = ('sine', 'step')
    #: Extra overrides for a row-specific reference (used instead of the columns).
    reference: tuple[str, ...] = ()
    #: The goal of the issue applies (bound held): delay <= 3 ms, limit >= the need.
    bound_goal: bool = True


def _scaled(name: str, factor: float) -> tuple[str, ...]:
    """Plant parameter at ``factor`` times the nominal (the plant's default is 1.1 nominal)."""
    nominal = {'link_inertia': 0.45, 'motor_inertia': 0.062, 'stiffness': 15.0}[name]
    return (f'plant.{name}:={nominal * factor!r}',)


ROWS: tuple[Row, ...] = (
    Row('nominal', 'the default: Section 5 plant, torque limit 100 N m'),
    Row('limit 50', 'torque limit 50 N m', ('controller.torque_limit:=50.0',)),
    Row('14-bit', '14-bit encoders, velocity = backward difference of the position',
        ENCODER_14_BIT),
    Row('14-bit filtered', '14-bit encoders, velocity = 100 Hz filtered difference',
        ('plant.sensors.encoder_counts:=16384',
         'plant.sensors.velocity:=filtered_difference')),
    Row('noise 1e-4', 'position noise 1e-4 rad, velocity = backward difference',
        ('plant.sensors.position_noise_std:=1e-4',
         'plant.sensors.velocity:=backward_difference')),
    Row('vel. noise 0.1', 'measured velocity with 0.1 rad/s noise',
        ('plant.sensors.velocity_noise_std:=0.1',)),
    *(Row(f'delay {d} ms', f'command acts {d} ms after its sample',
          (f'plant.timing.delay:={d / 1000.0!r}',), bound_goal=d <= 3) for d in (1, 2, 3, 5)),
    Row('jitter + stalls', 'lognormal jitter, median 0.5 ms, p99 3 ms; 30 ms stalls, '
        'one every 2 s on average', ('plant.timing.jitter_median:=0.0005',
                                     'plant.timing.jitter_p99:=0.003',
                                     'plant.timing.stall_interval:=2.0',
                                     'plant.timing.stall_duration:=0.03')),
    Row('500 Hz', 'control rate 500 Hz', ('*.rate_hz:=500.0',)),
    Row('250 Hz', 'control rate 250 Hz', ('*.rate_hz:=250.0',)),
    *(Row(f'{sym} x{f:g}', f'true {what} {f:g} x nominal', _scaled(name, f))
      for sym, name, what in (('I', 'link_inertia', 'link inertia'),
                              ('J', 'motor_inertia', 'motor inertia'),
                              ('K', 'stiffness', 'stiffness'))
      for f in (0.5, 2.0)),
    Row('link +2 N m', '2 N m link torque step at t = 2 s',
        ('plant.link_disturbance.step_times:=[2.0]',
         'plant.link_disturbance.step_values:=[2.0]')),
    Row('motor +2 N m', '2 N m motor torque step at t = 2 s',
        ('plant.motor_disturbance.step_times:=[2.0]',
         'plant.motor_disturbance.step_values:=[2.0]')),
    Row('1 rad step', '1 rad step from rest at t = 0', trajectories=('1 rad',),
        reference=('trajectory.kind:=step', 'trajectory.goal:=1.0')),
    Row('set-point change', '0 -> 0.5 rad at t = 2 s, after T1', trajectories=('0.5 @ 2 s',),
        reference=('trajectory.kind:=step', 'trajectory.initial:=0.0',
                   'trajectory.goal:=0.5', 'trajectory.step_time:=2.0')),
)


@dataclass
class RunResult:
    """One cell of the matrix (see the module docstring)."""

    row: str
    trajectory: str
    bound_held: bool
    widened_peak: float | None
    back_inside: float | None
    max_error_after_t1: float | None
    #: max |q - y_d| after T1: the user's error (a jump of y_d included).
    max_user_error_after_t1: float | None
    peak_torque: float
    rms_torque_after_t1: float | None
    restarts: int
    diverged: bool
    saturation_restarts: int = 0
    lock_recoveries: int = 0
    metrics: dict = field(default_factory=dict, repr=False)


def default_files(trajectory: str = 'sine') -> list[str]:
    """Return the default params file and a reference column's override files."""
    base = config_dir()
    return [str(base / 'default.yaml'),
            *(str(base / f) for f in TRAJECTORIES.get(trajectory, ()))]


def run_cell(row: Row, trajectory: str, duration: float = DURATION,
             files: Sequence[str | Path] | None = None,
             extra: Iterable[str] = ()) -> RunResult:
    """Run one row on one reference and summarise it."""
    files = list(files) if files is not None else default_files(trajectory)
    if row.reference:
        files = [f for f in files if not str(f).endswith('scenario_step.yaml')]
    loop = closed_loop(files, [*row.overrides, *row.reference, *extra])
    run = loop.run(duration)
    s = run.signals
    t, e, rho = s['time'], s['error'], s['bound']
    widened = s['widened_bound']
    m = compute_metrics(t, e, rho, s['torque_command'], run.settling_time)
    # The user's error q - y_d, not the law's: after a restart or a lock recovery the law
    # tracks a new blend from wherever the joint was, so its error says nothing about how far
    # the joint went (a locked loop's law error stayed below 1 rad while the link turned over
    # many times).
    user = compute_metrics(t, s['link_angle'] - s['reference'], rho, s['torque_command'],
                           run.settling_time)
    with np.errstate(invalid='ignore'):
        outside = ~(np.abs(e) < rho)
        wider = widened > rho * (1.0 + 1e-12)
    back = None
    if outside.any():
        last = int(np.nonzero(outside)[0][-1])
        back = float(t[last + 1]) if last + 1 < t.size else math.inf
    after = t >= run.settling_time
    tau = s['torque_command']
    return RunResult(
        row=row.name, trajectory=trajectory, bound_held=m['bound_held'],
        widened_peak=float(np.max(widened[wider])) if wider.any() else None,
        back_inside=back, max_error_after_t1=m['max_abs_error_after_T1'],
        max_user_error_after_t1=user['max_abs_error_after_T1'],
        peak_torque=m['max_abs_torque'],
        rms_torque_after_t1=(float(np.sqrt(np.mean(tau[after] ** 2))) if after.any()
                             else None),
        restarts=loop.controller.restarts, diverged=m['diverged'] or user['diverged'],
        saturation_restarts=loop.controller.saturation_restarts,
        lock_recoveries=loop.controller.lock_recoveries, metrics=m)


def run_matrix(rows: Iterable[Row] = ROWS, duration: float = DURATION) -> list[RunResult]:
    """Every row on each of its references."""
    return [run_cell(row, tr, duration) for row in rows for tr in row.trajectories]


def torque_need(trajectory: str = 'sine', files: Sequence[str | Path] | None = None,
                overrides: Iterable[str] = (), duration: float = 4.0,
                h: float = 1e-4) -> tuple[float, float]:
    """
    Return (peak over the run, peak from 1 s on) of the torque the reference needs, N m.

    The reference is what the law tracks: the blend (if configured) from the plant's initial
    state into y_d. Along it the true plant (Eq.(1) without friction and disturbances) needs
    theta = q + (I q'' + mgl/2 sin q) / K and tau = J theta'' + K (theta - q), so
    tau depends on q'''' through theta''; the derivatives are taken by central differences
    on a grid of ``h``. Added to it: the Coulomb friction of both sides (through the spring,
    a link torque c_l is c_l at the motor) and the peak of both external disturbances
    (their sines; steps are a row's business).
    """
    files = list(files) if files is not None else default_files(trajectory)
    plant = load_node(files, 'plant', '/', list(overrides))
    ctl = load_node(files, 'controller', '/', list(overrides))['controller']
    traj = Trajectory(load_node(files, 'trajectory', '/', list(overrides))['trajectory'])
    p = plant['plant']
    t = np.arange(-3, int(round(duration / h)) + 4) * h
    blend = ReferenceBlend(ctl.blend_time) if ctl.reference_blend != 'none' else None
    if blend is not None:
        blend.start(0.0, p.initial_link_angle, p.initial_link_velocity, traj.evaluate(0.0))

    def position(tt: float) -> float:
        ref = traj.evaluate(max(tt, 0.0))
        return (blend.evaluate(max(tt, 0.0), ref) if blend is not None else ref).position

    q = np.array([position(tt) for tt in t])
    d = [q]
    for _ in range(4):
        d.append(np.gradient(d[-1], h))
    q, qd, qdd, _, q4 = d
    g = 0.5 * p.gravity_torque
    # theta'' = q'' + (I q'''' + g (cos q q'' - sin q q'^2)) / K
    thdd = qdd + (p.link_inertia * q4 + g * (np.cos(q) * qdd - np.sin(q) * qd ** 2)) / p.stiffness
    tau = p.motor_inertia * thdd + p.link_inertia * qdd + g * np.sin(q)
    inner = slice(8, -8)  # the differences near the grid's ends are one-sided
    t, tau = t[inner], np.abs(tau[inner])
    keep = t >= 0.0
    extra = p.link_coulomb + p.motor_coulomb + sum(
        sum(abs(a) for a in plant[g_].sine_amplitudes)
        for g_ in ('link_disturbance', 'motor_disturbance'))
    return (float(np.max(tau[keep])) + extra, float(np.max(tau[t >= 1.0])) + extra)


def format_cell_value(x: float | None, fmt: str) -> str:
    """Format a number or a missing value."""
    return '—' if x is None else format(x, fmt)


def markdown(results: Sequence[RunResult]) -> str:
    """Return the matrix as a Markdown table."""
    lines = ['| row | reference | bound held | widened to (back inside ρ at) | '
             'max \\|e\\| after T1 | max \\|q − y_d\\| after T1 | peak \\|τ\\| | '
             'RMS τ after T1 | restarts | lock recoveries | diverged |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for r in results:
        if r.widened_peak is None and r.back_inside is None:
            widened = '—'
        else:
            if r.back_inside is None:
                back = 'never outside ρ'
            elif r.back_inside == math.inf:
                back = 'not back'
            else:
                back = f'{r.back_inside:.3f} s'
            widened = f'{format_cell_value(r.widened_peak, ".3g")} rad ({back})'
        lines.append(
            f'| {r.row} | {r.trajectory} | {"yes" if r.bound_held else "**no**"} | {widened} '
            f'| {format_cell_value(r.max_error_after_t1, ".2e")} rad '
            f'| {format_cell_value(r.max_user_error_after_t1, ".2e")} rad '
            f'| {r.peak_torque:.1f} N·m | {format_cell_value(r.rms_torque_after_t1, ".2f")} N·m '
            f'| {r.restarts} | {r.lock_recoveries} | {"**yes**" if r.diverged else "no"} |')
    return '\n'.join(lines)


@dataclass(frozen=True)
class MarginRow:
    """The sampled-loop analysis of one configuration at one frozen bound."""

    name: str
    bound: float
    bound_rate: float
    spectral_radius: float
    delay_margin_ms: dict[str, float]
    noise_14_bit: tuple[float, float]
    link_step: tuple[float, float]
    motor_step: tuple[float, float]


#: The configurations the analysis is printed for: name -> overrides.
MARGIN_CASES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ('nominal', ()), ('500 Hz', ('*.rate_hz:=500.0',)), ('250 Hz', ('*.rate_hz:=250.0',)),
    *((f'{sym} x{f:g}', _scaled(name, f)) for sym, name in (('I', 'link_inertia'),
                                                             ('J', 'motor_inertia'),
                                                             ('K', 'stiffness'))
      for f in (0.5, 2.0)))


def margins(files: Sequence[str | Path] | None = None, overrides: Iterable[str] = (),
            cases: Iterable[tuple[str, tuple[str, ...]]] = MARGIN_CASES,
            bounds: Iterable[tuple[float, float]] | None = None) -> list[MarginRow]:
    """
    Return the sampled-loop analysis (:mod:`fj_control.sim.margins`) of each case.

    For each case and frozen (rho, rho_dot) (default: rho_inf, and the EFTPF at 0.2 and
    0.4 s): spectral radius without delay; delay margin in ms with the exact velocity, a
    backward difference and a 100 Hz filtered difference; the standard deviation of the
    true error (rad) and of the torque (N m) with 14-bit encoders and a backward-difference
    velocity; peak |e| (rad) and peak |tau| (N m) after a 2 N m link and a 2 N m motor
    torque step.
    """
    from fj_control.config.schema import NODES
    from fj_control.core.performance import make_performance
    from fj_control.sim.margins import quantisation_covariance, SampledLoopModel

    files = list(files) if files is not None else default_files()
    cov = quantisation_covariance(16384)
    out = []
    for name, case in cases:
        ov = [*overrides, *case]
        groups = {n: load_node(files, n, '/', ov) for n in NODES}
        perf = make_performance(groups['controller']['performance'])
        pts = (list(bounds) if bounds is not None
               else [perf.evaluate(perf.settling_time), perf.evaluate(0.2),
                     perf.evaluate(0.4)])
        for rho, rate in pts:
            m = SampledLoopModel(groups, rho, rate)
            ms = 1e3 * m.dt
            dm = {v: m.delay_margin(v, max_delay=60.0 / ms) * ms
                  for v in ('measured', 'backward_difference', 'filtered_difference')}
            out.append(MarginRow(name, rho, rate, m.spectral_radius(), dm,
                                 m.noise_response(cov, velocity='backward_difference'),
                                 m.disturbance_step(link=2.0)[0::2],
                                 m.disturbance_step(motor=2.0)[0::2]))
    return out


def margins_markdown(rows: Sequence[MarginRow]) -> str:
    """Return the analysis as a Markdown table."""
    lines = ['| case | ρ, ρ̇ | radius | delay margin: exact / backward / filtered velocity | '
             r'14-bit: σ(e), σ(τ) | 2 N·m link step: peak \|e\|, \|τ\| | '
             '2 N·m motor step |', '|---|---|---|---|---|---|---|']
    for r in rows:
        dm = ' / '.join('∞' if math.isinf(v) else f'{v:.1f}'
                        for v in r.delay_margin_ms.values())
        lines.append(
            f'| {r.name} | {r.bound:.3g}, {r.bound_rate:.3g} | {r.spectral_radius:.4f} '
            f'| {dm} ms | {r.noise_14_bit[0]:.1e} rad, {r.noise_14_bit[1]:.1f} N·m '
            f'| {r.link_step[0]:.1e} rad, {r.link_step[1]:.1f} N·m '
            f'| {r.motor_step[0]:.1e} rad, {r.motor_step[1]:.1f} N·m |')
    return '\n'.join(lines)
