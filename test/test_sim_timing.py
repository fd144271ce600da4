"""
The timing model and the offline loop that follows it.

The delay distribution against its analytic quantiles, stall counts against the Poisson
law, loss rates against the binomial, seeds; the loop: ideal timing is the historical loop
bit for bit, a delay of one period shifts the applied torque by one sample, a lost sample
gives the controller dt = 2 periods, a stall is answered once, newest first, at its end;
``--timing-from`` reproduces a bag's delays.
"""

import math

import numpy as np
import pytest

from fj_control.bag import BagWriter
from fj_control.config.schema import closed_loop, load_node, NODES
from fj_control.config.topics import FLOAT64_ARRAY, TIMING_COLUMNS
from fj_control.core.params import ParamsError
from fj_control.sim.offline import ClosedLoop, SIGNALS
from fj_control.sim.timing import (
    recorded_schedule,
    TimingModel,
    TimingParams,
    TimingSchedule,
)
from fj_control.tools.cli import simulate

DEFAULT = 'config/default.yaml'
MS = 1_000_000


def _lognormal_pdf(x, median, sigma):
    z = math.log(x / median) / sigma
    return math.exp(-0.5 * z * z) / (x * sigma * math.sqrt(2.0 * math.pi))


def test_delay_quantiles_are_the_shifted_lognormals():
    p = TimingParams(delay=0.5e-3, jitter_median=0.2e-3, jitter_p99=1.5e-3, seed=11)
    # The parameters are the distribution's median and p99, analytically.
    assert p.delay_quantile(0.5) == pytest.approx(0.7e-3, rel=1e-12)
    assert p.delay_quantile(0.99) == pytest.approx(2.0e-3, rel=1e-12)
    n = 200_000
    # Samples 1 s apart: no command can overtake another, so the delays are the raw draws.
    sched = TimingModel(p).schedule(n, 1_000_000_000)
    delays = sched.delay_ns * 1e-9
    assert sched.answered.all() and (delays >= p.delay).all()
    for q in (0.05, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999):
        expected = p.delay_quantile(q)
        # Standard error of a sample quantile: sqrt(q (1 - q) / n) / f(x_q); 5 of them plus
        # the 0.5 ns rounding of each draw.
        se = math.sqrt(q * (1 - q) / n) / _lognormal_pdf(expected - p.delay, 0.2e-3,
                                                         p.jitter_sigma)
        assert abs(np.quantile(delays, q) - expected) <= 5 * se + 0.5e-9, q


def test_stall_arrivals_are_a_poisson_process():
    interval, horizon = 0.1, 10.0
    counts = []
    gaps = []
    for seed in range(200):
        p = TimingParams(stall_interval=interval, stall_duration=0.002, seed=seed)
        sched = TimingModel(p).schedule(int(horizon * 1000), MS)
        counts.append(sched.stall_arrivals)
        gaps.extend(np.diff(sched.stalls_ns[:, 0]) * 1e-9)
    counts = np.array(counts)
    mean = horizon / interval  # 100 arrivals expected per run
    # The mean of 200 Poisson(100) counts: standard error sqrt(100 / 200) = 0.71; 5 of them.
    assert abs(counts.mean() - mean) <= 5 * math.sqrt(mean / 200)
    # Poisson dispersion: variance = mean. The sample variance ratio of 200 draws has a
    # standard error of about sqrt(2 / 199) = 0.1: within 5 of them.
    assert abs(counts.var(ddof=1) / mean - 1.0) <= 0.5
    # Gaps between (merged) stall starts: exponential beyond the 2 ms a stall lasts, so
    # their mean is close to the interval (stalls merge with probability 2 %).
    assert np.mean(gaps) == pytest.approx(interval, rel=0.05)


def test_a_stall_is_answered_once_with_its_newest_sample_at_its_end():
    p = TimingParams(delay=0.2e-3, stall_interval=0.05, stall_duration=0.0123, seed=4)
    sched = TimingModel(p).schedule(5000, MS)
    assert len(sched.stalls_ns) > 10
    for start, end in sched.stalls_ns:
        inside = np.arange(-(-start // MS), min(-(-end // MS), 5000))
        if inside.size == 0:
            continue
        answered = inside[sched.answered[inside]]
        assert answered.tolist() == [inside[-1]]
        assert sched.apply_ns[inside[-1]] == end + 200_000
    outside = np.ones(5000, bool)
    for start, end in sched.stalls_ns:
        outside[-(-start // MS):-(-end // MS)] = False
    assert sched.answered[outside].all()


def test_seeds_reproduce_and_streams_are_independent():
    base = dict(jitter_median=1e-4, jitter_p99=1e-3, stall_interval=0.2, stall_duration=0.01,
                lost_state_probability=0.02)
    a = TimingModel(TimingParams(**base, seed=7)).schedule(20_000, MS)
    b = TimingModel(TimingParams(**base, seed=7)).schedule(20_000, MS)
    c = TimingModel(TimingParams(**base, seed=8)).schedule(20_000, MS)
    for name in ('answered', 'apply_ns', 'command_lost', 'state_lost', 'stalls_ns'):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.apply_ns, c.apply_ns)
    # Switching command loss on draws from its own stream: the other draws are unchanged.
    d = TimingModel(TimingParams(**base, lost_command_probability=0.1, seed=7)).schedule(
        20_000, MS)
    assert np.array_equal(a.state_lost, d.state_lost)
    assert np.array_equal(a.stalls_ns, d.stalls_ns)


@pytest.mark.parametrize('name', ['lost_state_probability', 'lost_command_probability'])
def test_loss_rates_are_the_probabilities(name):
    prob, n = 0.05, 100_000
    sched = TimingModel(TimingParams(**{name: prob}, seed=5)).schedule(n, MS)
    lost = sched.state_lost if name == 'lost_state_probability' else sched.command_lost
    # Binomial: standard error sqrt(p (1 - p) / n) = 6.9e-4; 5 of them.
    assert abs(lost.mean() - prob) <= 5 * math.sqrt(prob * (1 - prob) / n)
    if name == 'lost_state_probability':
        assert np.array_equal(sched.answered, ~lost)
    else:
        assert sched.answered.all() and (sched.apply_ns[lost] == -1).all()


def test_commands_act_in_order_and_never_before_their_delay():
    p = TimingParams(jitter_median=0.8e-3, jitter_p99=5e-3, seed=2)  # often > a period
    sched = TimingModel(p).schedule(20_000, MS)
    acts = sched.apply_ns
    assert (np.diff(acts) >= 0).all()
    rng_delay = TimingModel(TimingParams(jitter_median=0.8e-3, jitter_p99=5e-3, seed=2)
                            ).schedule(20_000, 10**12).delay_ns  # the raw draws
    assert (acts >= np.arange(20_000) * MS + rng_delay).all()
    assert (acts > np.arange(20_000) * MS + rng_delay).any()  # some were held back


@pytest.mark.parametrize('values', [dict(jitter_median=1e-3, jitter_p99=1e-3),
                                    dict(jitter_median=1e-3),
                                    dict(jitter_p99=1e-3),
                                    dict(stall_interval=1.0),
                                    dict(stall_duration=0.1)])
def test_inconsistent_timing_parameters_are_refused(values):
    with pytest.raises(ParamsError):
        TimingParams(**values)


# --- the offline loop ---------------------------------------------------------------------

def _historical_loop(loop: ClosedLoop, n: int) -> dict[str, np.ndarray]:
    """Run the five steps of the module docstring, written out again (the pre-model loop)."""
    from fj_control.core.sampling import Sampler
    plant, sensors, est = loop.plant, loop.sensors, loop.estimator
    sampler = Sampler(loop.dt_ns, origin_ns=0)
    out = {k: np.empty(n) for k in ('link_angle', 'motor_velocity', 'torque_command',
                                    'applied_torque', 'motor_disturbance_estimate')}
    for k in range(n):
        t, dt = sampler.step(k * loop.dt_ns)
        meas = sensors.measure(plant.state)
        applied = plant.applied_torque
        ref = loop.trajectory.evaluate(t)
        estimate = est.step(dt=dt, measurement=meas, applied_torque=applied)
        tau = loop.controller.step(t=t, dt=dt, measurement=meas, reference=ref,
                                   disturbance=estimate)
        for name, v in (('link_angle', plant.state[0]), ('motor_velocity', plant.state[3]),
                        ('torque_command', tau), ('applied_torque', applied),
                        ('motor_disturbance_estimate', estimate[1])):
            out[name][k] = v
        plant.step(tau, dt)
    return out


def test_ideal_models_are_the_historical_loop_bit_for_bit():
    fast = closed_loop([DEFAULT]).run(1.0)
    general = closed_loop([DEFAULT]).run(1.0, general=True)
    for name in SIGNALS:
        assert np.array_equal(fast[name], general[name], equal_nan=True), name
    old = _historical_loop(closed_loop([DEFAULT]), len(fast['time']))
    for name, values in old.items():
        assert np.array_equal(fast[name], values), name
    assert (fast['answered'] == 1.0).all() and (fast['command_delay'] == 0.0).all()


def test_a_delay_of_one_period_shifts_the_applied_torque_by_one_sample():
    run = closed_loop([DEFAULT], ['plant.timing.delay:=0.001']).run(0.5)
    tau, applied = run['torque_command'], run['applied_torque']
    # Without delay tau_k acts over [t_k, t_k+1) and is reported at k + 1; with one period
    # it acts over [t_k+1, t_k+2) and is reported at k + 2.
    assert np.array_equal(applied[2:], tau[:-2])
    assert applied[0] == applied[1] == 0.0
    assert np.array_equal(run['command_delay'], np.full(len(tau), 1e-3))


def test_a_fractional_delay_reports_the_mean_torque_of_the_period():
    run = closed_loop([DEFAULT], ['plant.timing.delay:=0.00025']).run(0.2)
    tau, applied = run['torque_command'], run['applied_torque']
    # Over [t_k, t_k+1): tau_{k-1} for a quarter period, then tau_k.
    expected = 0.25 * tau[:-2] + 0.75 * tau[1:-1]
    np.testing.assert_allclose(applied[2:], expected, rtol=1e-12, atol=1e-9)


def _groups(overrides=()):
    return {node: load_node([DEFAULT], node, '/', list(overrides)) for node in NODES}


def _spy(loop):
    calls = []
    step = loop.controller.step

    def spy(**kwargs):
        calls.append((kwargs['t'], kwargs['dt']))
        return step(**kwargs)
    loop.controller.step = spy
    return calls


def _schedule(answered, delays_ns, period_ns=MS):
    n = len(answered)
    answered = np.asarray(answered, bool)
    apply = np.where(answered, np.arange(n) * period_ns + np.asarray(delays_ns), -1)
    return TimingSchedule(period_ns, answered, apply.astype(np.int64), np.zeros(n, bool),
                          ~answered, np.empty((0, 2), dtype=np.int64))


def test_a_lost_sample_gives_the_controller_two_periods():
    n = 101
    answered = np.ones(n, bool)
    answered[[5, 40, 41]] = False
    loop = ClosedLoop(_groups(), schedule=lambda n_, p: _schedule(answered, np.zeros(n)))
    calls = _spy(loop)
    run = loop.run(0.1)
    ts = [t for t, _ in calls]
    dts = [dt for _, dt in calls]
    assert len(calls) == n - 3
    assert ts[5] == pytest.approx(6e-3) and dts[5] == pytest.approx(2e-3, rel=1e-12)
    assert ts[39] == pytest.approx(42e-3) and dts[39] == pytest.approx(3e-3, rel=1e-12)
    assert np.array_equal(run['answered'], answered.astype(float))
    # The command of sample 4 is held over the lost sample 5's period.
    assert run['applied_torque'][6] == run['torque_command'][4]


def test_timing_from_a_bag_reproduces_its_delays(tmp_path):
    rng = np.random.default_rng(3)
    n = 500
    t0 = 1_765_000_000.0  # a system-clock stamp, s
    answered = rng.random(n) > 0.03
    answered[0] = True
    latency = rng.uniform(0.55e-3, 0.95e-3, n)
    latency[rng.choice(n, 20, replace=False)] = 1.5e-3  # commands that act a period late
    no_command = 200  # a step that failed: its row has no latency
    latency[no_command] = np.nan
    k = np.flatnonzero(answered)
    bag, _ = _timing_bag(tmp_path / 'free', t0, k, latency[k], rng)
    recorded = simulate.read_recorded_timing(bag, MS)
    assert recorded.filled == 0  # the gaps are the controller's (its rows' periods span them)
    assert recorded.duration == pytest.approx(k[-1] * 1e-3, abs=1e-6)
    loop = ClosedLoop(_groups(), schedule=recorded.schedule())
    calls = _spy(loop)
    run = loop.run(k[-1] * 1e-3)
    got = run['answered'].astype(bool)
    assert np.array_equal(got, answered[:len(got)])
    acts = answered[:len(got)].copy()
    acts[no_command] = False
    delay = run['command_delay']
    assert np.isnan(delay[~acts]).all()
    # Each command acts its recorded latency after its sample (to the nanosecond the
    # schedule keeps; the latencies were made so that none overtakes its predecessor).
    np.testing.assert_allclose(delay[acts], latency[:len(got)][acts], rtol=0, atol=0.6e-9)
    # The controller's dt are the recorded stamps' intervals.
    np.testing.assert_allclose([dt for _, dt in calls][1:], np.diff(k) * 1e-3, rtol=1e-9)
    # The command-line tool takes the recording's length as its duration by default.
    out = tmp_path / 'm.json'
    assert simulate.main([DEFAULT, '--timing-from', str(bag), '--quiet', '--metrics',
                          str(out)]) == 0
    import json
    assert json.loads(out.read_text())['samples'] == len(got)


def _timing_bag(path, t0, k, latency, rng, batches=5, drop=()):
    """
    Write the controller's loop timing of answered samples ``k`` (1 ms grid from ``t0``).

    Each row's period is the time since the controller's previous step, as the node
    records it; batch numbers in ``drop`` are not written (a recorder that lost them).
    Return the bag and the rows of each batch.
    """
    stamp = t0 + k * 1e-3
    input_age = rng.uniform(50e-6, 100e-6, k.size)
    step = stamp + input_age
    period = np.diff(step, prepend=step[0] - 1e-3)
    rows = np.column_stack([step, period, input_age, latency])
    split = np.array_split(rows, batches)
    with BagWriter(path) as writer:
        writer.add_topic('/controller/loop_timing', FLOAT64_ARRAY)
        for i, batch in enumerate(split):
            if i in drop:
                continue
            msg = {'layout': {'dim': [
                {'label': 'sample', 'size': len(batch), 'stride': batch.size},
                {'label': ','.join(TIMING_COLUMNS['controller']), 'size': 4, 'stride': 4}],
                'data_offset': 0}, 'data': batch.ravel().tolist()}
            writer.write_message('/controller/loop_timing', msg, int((t0 + 0.1 * i) * 1e9))
    return path, split


def test_timing_from_a_bag_fills_the_rows_the_recorder_lost(tmp_path):
    """A lost batch is not a 100 ms stall: its samples are answered, at the median delay."""
    rng = np.random.default_rng(4)
    t0 = 1_765_000_000.0
    answered = np.ones(500, bool)
    answered[[30, 31, 250, 251, 252]] = False  # the controller's own gaps: kept
    k = np.flatnonzero(answered)
    latency = rng.uniform(0.5e-3, 0.9e-3, k.size)
    bag, split = _timing_bag(tmp_path / 'lossy', t0, k, latency, rng, drop=(2,))
    recorded = simulate.read_recorded_timing(bag, MS)
    before, after = split[1][-1], split[3][0]  # the rows around the lost batch
    missing = int(round((after[0] - after[2] - (before[0] - before[2])) * 1e3)) - 1
    assert recorded.filled_gaps == 1 and recorded.filled == missing
    assert missing >= len(split[2])  # every answered sample of the batch, and its gaps
    sched = recorded.schedule()(len(answered), MS)
    lost_span = np.zeros(len(answered), bool)
    lost_span[k[len(split[0]) + len(split[1]) - 1] + 1:k[len(split[0]) + len(split[1])
                                                       + len(split[2])]] = True
    # Outside the lost batch, the answered samples are the recording's; inside, all are.
    assert np.array_equal(sched.answered[~lost_span], answered[~lost_span])
    assert sched.answered[lost_span].all()
    median = np.median(np.rint(np.concatenate([split[i][:, 3] for i in (0, 1, 3, 4)])
                               * 1e9))
    assert np.all(np.abs(sched.delay_ns[lost_span] - median) <= 1)


def test_recorded_schedule_keeps_a_late_stamp_in_its_place():
    # Stamps 0, 1.6, 2.0, 5.1 periods: gaps round to 2, 1 (at least one), 3.
    stamps = np.array([0, 1.6, 2.0, 5.1]) * MS
    sched = recorded_schedule(stamps.astype(np.int64), np.full(4, 100), 7, MS)
    assert np.flatnonzero(sched.answered).tolist() == [0, 2, 3, 6]
    assert (sched.delay_ns[sched.answered] == 100).all()
