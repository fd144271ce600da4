"""
The free-running graph at 1 kHz holds the prescribed bound after T1.

``fj-run`` runs plant, estimator, controller and trajectory on wall-clock timers for
``DURATION_S``, as separate processes and composed in one container process. The test node
records the controller's ``tracking_error`` and
``performance_bound``; once the bound has reached rho_inf (T1 after the controller's first
step) every error must lie inside the bound in force (rho_inf, or the widened bound while
the torque saturates: the saturation-aware bound); a stall of the machine may restart rho
(a fault that clears by itself, the law's re-entry after the stall), and then the longest
stretch at rho_inf is judged. The rates the nodes achieved (their own
end-of-run reports) are printed and only loosely checked: two cores run four 1 kHz Python
nodes and the test.

The params are config/default.yaml: the default is made for free-running (a delay margin of
about 10 ms, docs/hardware.md), with the paper's rho (rho_inf = 0.02 rad, T1 = 0.5 s).
"""

import json
import math
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

from node_harness import against_bound_in_force, FREERUN_PARAMS, Process, wait_until
import pytest

from fj_control.config.schema import load_node

ROOT = Path(__file__).resolve().parents[1]
PARAMS = FREERUN_PARAMS
#: Seconds of control judged (from the controller's start).
DURATION_S = 5.0
#: The controller's log line when it starts controlling.
CONTROLLING = 'torque_command subscriber present for'
#: The graph must start controlling within this.
START_TIMEOUT_S = 60.0
#: Every process is up and discovery has settled before the controller's first step.
WARMUP_S = 1.0
#: Generous: the achieved rate only has to show the loop ran at the order of 1 kHz.
MIN_RATE_HZ = 200.0
MARGIN_S = 0.1
#: The graph's rate (config/default.yaml's rate_hz).
RATE_HZ = load_node(PARAMS, 'plant')['loop'].rate_hz
#: The bound held at rho_inf over at least this much control (counted in steps), s.
MIN_AT_INF_S = 0.5


def _rates(output):
    rates = {}
    for line in output.splitlines():
        # The logger name, not fj-run's prefix: composed, every line is [container]'s.
        m = re.search(r'\[(\w+)\]: .*\(([\d.]+) Hz\)', line)
        if m:
            rates[m.group(1)] = float(m.group(2))
    return rates


@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_free_running_graph_holds_the_bound_after_t1(ros_env, tmp_path, composed):
    perf = load_node(PARAMS, 'controller')['performance']
    # The test's recorder is a process of its own, real-time below the graph (topic_dump.py).
    ready = tmp_path / 'dump_ready'
    dump = subprocess.Popen([sys.executable, str(ROOT / 'test' / 'topic_dump.py'),
                             str(START_TIMEOUT_S + 60.0), str(ready),
                             'tracking_error', 'performance_bound', 'widened_bound'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ros_env)
    if not wait_until(ready.exists, START_TIMEOUT_S):
        dump.kill()
        pytest.fail(f'topic_dump did not subscribe:\n{dump.communicate()[1]}')
    # Run for DURATION_S of control, counted from the controller's start: the processes'
    # start-up (discovery, activation, warm-up) takes what the machine gives, and a fixed
    # run length that includes it left too little control on a busy machine (CI: 0.5 s).
    # --realtime: the deployment a free-running Python loop needs on a machine with other
    # load (docs/performance.md, "Real-time options"); without it a CPU hog beside the test
    # starves the 1 kHz loop and the bound is lost, as it would be on a real joint.
    proc = Process([sys.executable, '-m', 'fj_control.tools.cli.run', *PARAMS, '--no-record',
                    '--realtime',
                    '-p', f'controller.warmup:={WARMUP_S}',
                    # A stall of the machine (> input_timeout) latches a fault; clear it by
                    # itself so that a stall costs a restart of rho, not the whole run.
                    '-p', 'controller.fault_auto_reset:=0.2',
                    *(['--composed'] if composed else [])],
                   ros_env)
    try:
        started = wait_until(lambda: CONTROLLING in proc.output, START_TIMEOUT_S)
        assert started, f'the controller did not start:\n{proc.output}'
        time.sleep(DURATION_S)
        code = proc.stop(30.0)
        assert code == 0, f'fj-run exit {code}:\n{proc.output}'
        dump.send_signal(signal.SIGINT)
        out, err = dump.communicate(timeout=30.0)
    finally:
        proc.stop()
        if dump.poll() is None:
            dump.kill()
    assert out, f'topic_dump printed nothing (exit {dump.returncode}):\n{err}'
    data = json.loads(out)
    errors, bounds = data['tracking_error'], data['performance_bound']
    rates = _rates(proc.output)
    report = [line for line in proc.output.splitlines() if '[controller]:' in line]
    print(f'\nfree-running achieved rates (Hz): {rates}; recorded {len(bounds)} '
          f'performance_bound, {len(errors)} tracking_error messages\n{report[-1]}')
    assert set(rates) >= {'plant', 'estimator', 'controller', 'trajectory'}, proc.output
    # Generous: the loop ran at the order of 1 kHz (two cores, four nodes, the test).
    assert min(rates.values()) >= MIN_RATE_HZ, rates
    assert errors and bounds, (proc.output, err)
    assert all(math.isfinite(v) for _, v in errors + bounds)
    assert all(v >= perf.final_bound for _, v in bounds)
    # T1 passed when the bound reached rho_inf; errors received from then on (plus a margin
    # for the two topics' transport) must be inside it. A stall of the machine can end a
    # stretch at rho_inf: a fault that clears by itself, or the law's re-entry after the
    # stall (saturation_restart) restarts rho from rho(0). Judge the longest stretch at
    # rho_inf, and of a stretch that a restart ended not its last MARGIN_S (the stall).
    stretches, first = [], None
    for i, (_, v) in enumerate(bounds + [(math.inf, math.nan)]):
        if v == perf.final_bound and first is None:
            first = i
        elif v != perf.final_bound and first is not None:
            stretches.append((first, i))
            first = None
    assert stretches, 'the bound never reached rho_inf'
    start, end = max(stretches, key=lambda s: s[1] - s[0])
    reached = bounds[start][0]
    left = bounds[end][0] - MARGIN_S if end < len(bounds) else math.inf
    # Each against the bound in force: the widened one while the torque saturates.
    after = against_bound_in_force([(t, v) for t, v in errors
                                    if reached + MARGIN_S < t < left],
                                   data['widened_bound'], perf.final_bound)
    # How long the bound stayed at rho_inf, from the steps received (not from this reader's
    # receive times, which a dump starved below the graph compresses into its catch-up at
    # the end): the controller steps once per joint state, and the plant publishes at most
    # one per half period, so n steps span at least n half periods.
    steps_at_inf = end - start
    controlled = steps_at_inf * 0.5 / RATE_HZ
    worst = max(e for e, _ in after)
    print(f'bound at rho_inf for at least {controlled:.2f} s ({steps_at_inf} steps '
          f'received): {len(after)} errors checked, max |e| {worst:.3g} rad (rho_inf = '
          f'{perf.final_bound} rad, widened to at most {max(b for _, b in after):.3g} rad)')
    assert controlled >= MIN_AT_INF_S and len(after) >= 0.5 * steps_at_inf, \
        (controlled, len(after), steps_at_inf)
    outside = [(e, b) for e, b in after if e >= b]
    assert not outside, (outside[:5], '\n'.join(report))
