"""
The free-running graph at 1 kHz holds the prescribed bound after T1.

``fj-run`` runs plant, estimator, controller and trajectory on wall-clock timers for
``DURATION_S``, as separate processes and composed in one container process. The test's
recorder takes the controller's ``controller/performance`` rows (each step's stamp, error,
bound, widened bound); once the bound has reached rho_inf (T1 after the controller's first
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

from node_harness import FREERUN_PARAMS, outside_bound_in_force, Process, select_rows, wait_until
import numpy as np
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
#: Of a stretch at rho_inf that a restart ended, its last MARGIN_S (the stall) is not judged.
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
                             str(START_TIMEOUT_S + 60.0), str(ready)],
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
    table = np.asarray(data['rows'], dtype=float).reshape(-1, len(data['columns']))
    rows = {c: table[:, i] for i, c in enumerate(data['columns'])}
    stamps, bounds = rows['stamp'], rows['bound']
    rates = _rates(proc.output)
    report = [line for line in proc.output.splitlines() if '[controller]:' in line]
    print(f'\nfree-running achieved rates (Hz): {rates}; recorded {stamps.size} steps '
          f'(controller/performance rows)\n{report[-1]}')
    assert set(rates) >= {'plant', 'estimator', 'controller', 'trajectory'}, proc.output
    # Generous: the loop ran at the order of 1 kHz (two cores, four nodes, the test).
    assert min(rates.values()) >= MIN_RATE_HZ, rates
    assert stamps.size, (proc.output, err)
    assert np.all(np.diff(stamps) > 0), 'performance rows out of order or repeated'
    assert np.isfinite(table).all()
    assert np.all(bounds >= perf.final_bound)
    # T1 passed when the bound reached rho_inf; every step from then on must be inside it.
    # A stall of the machine can end a stretch at rho_inf: a fault that clears by itself,
    # or the law's re-entry after the stall (saturation_restart) restarts rho from rho(0).
    # Judge the longest stretch at rho_inf (by the stamps of its steps: the joint states'
    # times), and of a stretch that a restart ended not its last MARGIN_S (the stall).
    at_inf = np.concatenate([[False], bounds == perf.final_bound, [False]])
    edges = np.flatnonzero(np.diff(at_inf.astype(int)))
    stretches = list(zip(edges[::2], edges[1::2]))  # [start, end) row indices
    assert stretches, 'the bound never reached rho_inf'
    start, end = max(stretches, key=lambda s: stamps[s[1] - 1] - stamps[s[0]])
    left = stamps[end - 1] - MARGIN_S if end < stamps.size else math.inf
    keep = np.zeros(stamps.size, bool)
    keep[start:end] = True
    after = select_rows(rows, keep & (stamps < left))
    controlled = stamps[end - 1] - stamps[start]
    worst = float(np.max(np.abs(after['error'])))
    print(f'bound at rho_inf for {controlled:.2f} s ({end - start} steps): '
          f'{after["error"].size} errors checked, max |e| {worst:.3g} rad (rho_inf = '
          f'{perf.final_bound} rad, widened to at most {np.max(after["widened_bound"]):.3g} '
          'rad)')
    # The loop answered at the order of 1 kHz over the stretch judged (generous).
    assert controlled >= MIN_AT_INF_S and end - start >= MIN_RATE_HZ * controlled, \
        (controlled, end - start)
    outside = outside_bound_in_force(after, perf.final_bound)
    assert not outside, (outside[:5], '\n'.join(report))
