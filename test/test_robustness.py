"""
The robustness matrix of the default (fj_control.tools.robustness) as assertions.

The goal of the hardware issue: the prescribed bound held in every row with a command delay
<= 3 ms and a torque limit >= what the reference needs, and no divergence in any row. The
default misses it in three cells, named in KNOWN_LOSSES with the reason (docs/hardware.md);
every other cell must hold it without a lock recovery; two of the three take the joint more
than half a turn from y_d (KNOWN_EXCURSIONS: "diverged" by the |q - y_d| > pi rule), no
other cell may. A change that makes a known loss hold should move it out of the sets.
"""

from functools import cache

import numpy as np
import pytest

from fj_control.config.schema import load_node, NODES
from fj_control.sim.margins import quantisation_covariance, SampledLoopModel
from fj_control.sim.stability import closed_loop_jacobian
from fj_control.tools.robustness import (
    default_files,
    markdown,
    Row,
    ROWS,
    run_cell,
    run_matrix,
    torque_need,
)

#: The matrix is run for 4 s: T1 (0.5 s) and the steps at 2 s with 2 s after each.
#: Cells where the default loses the bound (docs/hardware.md, "What the default cannot do"):
#: twice the link inertia on the start into sin 2t, and half the stiffness; the loop
#: saturates outside the bound, and the lock recovery holds and re-enters (twice the inertia:
#: back inside later; half the stiffness, unstable at rho_inf by the analysis: again and
#: again).
KNOWN_LOSSES = {('I x2', 'sine'), ('K x0.5', 'sine'), ('K x0.5', 'step')}
#: Of those, the cells where the joint goes more than pi from y_d in the recoveries.
KNOWN_EXCURSIONS = {('K x0.5', 'sine'), ('K x0.5', 'step')}


@cache
def matrix():
    return {(r.row, r.trajectory): r for r in run_matrix(duration=4.0)}


def test_every_row_is_run_on_its_references():
    cells = matrix()
    assert len(cells) == sum(len(r.trajectories) for r in ROWS)
    assert markdown(list(cells.values())).count('\n') == len(cells) + 1


@pytest.mark.parametrize('row', ROWS, ids=[r.name for r in ROWS])
def test_row(row):
    for trajectory in row.trajectories:
        r = matrix()[(row.name, trajectory)]
        assert r.diverged == ((row.name, trajectory) in KNOWN_EXCURSIONS), (row.name, trajectory)
        assert r.max_error_after_t1 is not None and np.isfinite(r.peak_torque)
        if (row.name, trajectory) in KNOWN_LOSSES or not row.bound_goal:
            continue
        # No lock recovery where the loop holds: noise at the limit is no lock.
        assert r.lock_recoveries == 0, (row.name, trajectory)
        assert r.bound_held, (row.name, trajectory)
        # Held means |e| < rho_inf after T1 at every sample.
        assert r.max_error_after_t1 < 0.02
        # The only restarts of a held cell are re-entries after a stall that left the command
        # at the limit (saturation_restart): never a bound exit.
        assert r.restarts == r.saturation_restarts


def test_known_losses_are_still_losses_and_bounded():
    """Keeps KNOWN_LOSSES honest: each is a loss today (not a stale entry), and bounded."""
    for cell in KNOWN_LOSSES:
        r = matrix()[cell]
        assert not r.bound_held and r.lock_recoveries >= 1, cell
        # Bounded: the joint stays within two turns of y_d (the lock without the recovery
        # took it tens of radians away: test_core_closed_loop's pulse test).
        assert r.max_user_error_after_t1 < 4 * np.pi, cell
        if cell not in KNOWN_EXCURSIONS:
            assert r.max_user_error_after_t1 < np.pi and r.back_inside < 4.0, cell


def test_torque_need_is_the_inverse_dynamics_of_the_reference():
    sine = torque_need('sine')
    step = torque_need('step')
    # After the blend: sin 2t on the Section 5 plant needs at most
    # J 4 (1 + ...) + |I q'' + 2.5 sin q| + friction and disturbances: about 0.5 N m.
    assert 0.2 <= sine[1] <= 1.0
    # Holding 0.5 rad against gravity: 2.5 sin 0.5 = 1.2 N m, plus 0.4 N m of bounds.
    assert step[1] == pytest.approx(2.5 * np.sin(0.5) + 0.4, abs=0.02)
    # The start into y_d by T1 costs more than the steady state.
    assert sine[0] > 10 * sine[1] and step[0] > 3 * step[1]


@pytest.mark.parametrize('trajectory, factor', [('sine', 1.0), ('step', 1.25)])
def test_a_limit_at_the_need_holds_the_bound(trajectory, factor):
    need = torque_need(trajectory)[0]
    r = run_cell(Row('limit', '', (f'controller.torque_limit:={factor * need!r}',)),
                 trajectory, 4.0)
    assert r.bound_held and not r.diverged


@pytest.mark.parametrize('trajectory', ['sine', 'step'])
def test_a_limit_below_the_need_degrades_without_diverging(trajectory):
    need = torque_need(trajectory)[0]
    r = run_cell(Row('limit', '', (f'controller.torque_limit:={0.5 * need!r}',)),
                 trajectory, 4.0)
    assert not r.diverged and r.peak_torque <= 0.5 * need * (1 + 1e-12)


# -- the sampled-loop analysis behind the default -----------------------------------------------

def groups(overrides=()):
    return {n: load_node(default_files(), n, '/', list(overrides)) for n in NODES}


def test_analysis_without_delay_is_the_frozen_time_jacobian():
    """Two independent linearisations of the same loop: the same non-zero spectrum."""
    g = groups()
    model = SampledLoopModel(g, 0.02)
    mine = np.linalg.eigvals(model.matrices(0.0, 'measured')[0])
    ref = np.linalg.eigvals(closed_loop_jacobian(g, 0.02)[0])
    mine = np.sort(np.abs(mine[np.abs(mine) > 1e-6]))
    ref = np.sort(np.abs(ref[np.abs(ref) > 1e-6]))
    assert mine.size == ref.size
    np.testing.assert_allclose(mine, ref, rtol=1e-5, atol=1e-7)


def test_delay_states_and_velocity_states_are_counted():
    model = SampledLoopModel(groups(), 0.02)
    n0 = model.matrices(0.0)[0].shape[0]
    assert model.matrices(3.0)[0].shape[0] == n0 + 3
    assert model.matrices(2.5)[0].shape[0] == n0 + 3
    assert model.matrices(0.0, 'backward_difference')[0].shape[0] == n0 + 2
    assert model.matrices(0.0, 'filtered_difference')[0].shape[0] == n0 + 4


def test_noise_response_matches_a_simulation_of_the_linear_map():
    """The Lyapunov solution against 200 000 steps of X' = M X + N n (seeded)."""
    model = SampledLoopModel(groups(), 0.02)
    cov = quantisation_covariance(16384)
    big, noise, c, c_n = model.matrices(1.0, 'backward_difference')
    want_e, want_tau = model.noise_response(cov, 1.0, 'backward_difference')
    rng = np.random.default_rng(7)
    sd = np.sqrt(np.diag(cov))
    x = np.zeros(big.shape[0])
    n_steps, burn = 200_000, 5_000
    es, taus = np.empty(n_steps), np.empty(n_steps)
    for k in range(n_steps):
        n = sd * rng.standard_normal(4)
        taus[k] = c @ x + c_n @ n
        x = big @ x + noise @ n
        es[k] = x[0]
    # The samples are correlated over the slowest mode (~1 s = 1000 steps): some 200
    # independent blocks, so the sample standard deviation is good to ~10 %.
    assert np.std(es[burn:]) == pytest.approx(want_e, rel=0.15)
    assert np.std(taus[burn:]) == pytest.approx(want_tau, rel=0.05)


def test_default_margins():
    """The margins docs/hardware.md prints for the default, at rho_inf."""
    model = SampledLoopModel(groups(), 0.02)
    assert model.spectral_radius() < 1.0
    dt_ms = 1e3 * model.dt
    # Delay margin > 5 ms with the exact and a backward-difference velocity (observed 11.0,
    # 10.1 ms), > 3 ms with a 100 Hz filtered difference (8.2 ms).
    assert model.delay_margin() * dt_ms > 5.0
    assert model.delay_margin('backward_difference') * dt_ms > 5.0
    assert model.delay_margin('filtered_difference') * dt_ms > 3.0
    # 14-bit encoders, backward-difference velocity: the torque noise is tens of N m, not
    # the earlier default's thousands (observed 16.6 N m; 9106 before).
    e, tau = model.noise_response(quantisation_covariance(16384),
                                  velocity='backward_difference')
    assert e < 1e-4 and tau < 25.0
    # A 2 N m link torque step: peak error well inside rho_inf, peak torque tens of N m
    # (observed 3.8e-3 rad, 31.6 N m; the earlier default asked 444 N m).
    peak_e, _, peak_tau = model.disturbance_step(link=2.0)
    assert peak_e < 0.25 * 0.02 and peak_tau < 50.0
