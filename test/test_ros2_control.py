"""
The graph next to a driver shaped like ros2_control, and the watchdog beside it.

The driver (test/ros2_control_driver.py, a process of its own) is joint_state_broadcaster
plus effort_controllers/JointGroupEffortController over the simulated joint on the wall
clock: every joint of its hardware in its own order with an extra joint, NaN for the
interfaces a joint lacks, Float64MultiArray commands ordered by the group's joints, the last
command held forever. The estimator, the controller and the trajectory run composed, in one
process (the controller's ``command_outputs`` float64 for the trajectory's start and
float64_multi_array for the driver, ``effort_controller_joints`` the group's), the command
watchdog as a process (the default command_timeout, 0.1 s), all free-running with the
free-running defaults. (Composed, not a process each: four 1 kHz Python processes took
nearly both cores here, and this test's reader, below them, received a few percent.)

Every process runs with fj-run --realtime's options (the driver like ros2_control_node's
update thread), which hold the loop against other load on the machine.

Checked: once rho has stayed at rho_inf for :data:`AT_INF_S` since its last restart (a
stall of the machine beyond command_timeout restarts it), |e| inside the bound in force over
that stretch (rho_inf, widened while the torque saturates; the controller's performance
rows, a step each),
with commands of the group's layout (the wrist's entry 0, the motor's finite within
torque_limit); then the controller's process is killed (SIGKILL) and the driver, which
holds the last command until then, applies zero within command_timeout + check_period
(plus scheduling slack) of the last command, and ends at zero (judged on the driver's log of
its reads); a late
command of the dead controller is cut again by the watchdog's repeated zero within
repeat_period.
"""

import math
from pathlib import Path
import sys
import time

from node_harness import (
    FREERUN_PARAMS,
    outside_bound_in_force,
    performance_rows,
    Process,
    REALTIME_ARGS,
    Recorder,
    Ros,
    select_rows,
    wait_until,
)
import numpy as np
from std_msgs.msg import Float64MultiArray

from fj_control.config.graph import CONTAINER, WATCHDOG
from fj_control.config.schema import load_node
from fj_control.config.shells import WatchdogShellParams
from fj_control.config.topics import PERFORMANCE_TOPIC
from fj_control.ros.command_outputs import WATCHDOG_MARK
from fj_control.tools.cli.run import find_executable

DRIVER = Path(__file__).with_name('ros2_control_driver.py')
GROUP = '[wrist_joint,fj_motor]'
WATCH = WatchdogShellParams()
#: Scheduling slack on the zero's deadline: two cores shared by the graph, the driver, the
#: watchdog and this test stall a process for 10-30 ms now and then (docs/performance.md);
#: the deadline is command_timeout + check_period + a driver cycle + this.
SLACK_S = 0.1
#: Control judged: rho at rho_inf this long, after its last restart, s.
AT_INF_S = 1.0
#: The driver's reads are awaited until this long past the zero's deadline, s.
ZERO_HELD_S = 0.3
#: The driver's reads judged start this long before the kill (the controller commanding).
KILL_LEAD_NS = 200_000_000
#: A driver cycle (1 ms) and a command's transport to it, with a margin, s.
DRIVER_JITTER_S = 0.01


def _marked(msg):
    return bool(msg.layout.dim) and msg.layout.dim[0].label == WATCHDOG_MARK


def test_a_ros2_control_driver_is_controlled_and_zeroed_when_the_controller_dies(ros_env,
                                                                                  tmp_path):
    params = list(FREERUN_PARAMS)
    files = [a for f in params for a in ('--params-file', f)]
    ctl = load_node(params, 'controller')
    rho_inf, limit = ctl['performance'].final_bound, ctl['controller'].torque_limit
    ros = Ros('ros2_control_test', realtime=True)
    rec = Recorder(ros, {'/effort_controller/commands': Float64MultiArray,
                         PERFORMANCE_TOPIC: Float64MultiArray})
    reads_path = tmp_path / 'driver_reads.npz'
    outputs_file = tmp_path / 'command_outputs.yaml'
    outputs_file.write_text(
        'controller:\n  ros__parameters:\n'
        '    command_outputs: [float64, float64_multi_array]\n'
        f'    effort_controller_joints: {GROUP}\n')
    driver = Process([sys.executable, DRIVER, reads_path, *params], ros_env)
    watchdog = Process([find_executable(WATCHDOG), '--ros-args', '-p', f'joints:={GROUP}',
                        *REALTIME_ARGS], ros_env)
    controller = Process([find_executable(CONTAINER), '--nodes', 'estimator', 'controller',
                          'trajectory', '--ros-args', *files, '--params-file', outputs_file,
                          *REALTIME_ARGS], ros_env)
    procs = (controller, watchdog, driver)
    try:
        started = wait_until(lambda: any(m.data[1] != 0.0 for _, m in
                                         rec.get('/effort_controller/commands')), 30.0)
        assert started, '\n'.join(p.output for p in procs)
        # The last stretch at rho_inf, AT_INF_S long: a stall of this shared machine beyond
        # command_timeout zeroes the driver (the watchdog's job) and the link sags; rho then
        # restarts from rho(0) (bound_exit restart), as on hardware, and the test waits for
        # the next stretch.
        def stretch():
            rows = performance_rows(rec.get(PERFORMANCE_TOPIC))
            wide = np.flatnonzero(rows['bound'] != rho_inf)
            first = int(wide[-1]) + 1 if wide.size else 0
            stamps = rows['stamp'][first:]
            return (stamps.size and stamps[-1] - stamps[0] >= AT_INF_S
                    and select_rows(rows, np.arange(rows['stamp'].size) >= first))
        judged = wait_until(stretch, 30.0)
        assert judged, 'rho never stayed at rho_inf for AT_INF_S'
        end = time.monotonic()
        commands = [m for t, m in rec.get('/effort_controller/commands') if t > end - 1.0]
        # This reader must hear the watchdog's zeros: both writers of the topic matched to it
        # before the kill (a stretch reached early can come before discovery has matched the
        # watchdog's writer to this reader, which then receives none of its zeros).
        assert wait_until(lambda: rec.matched('/effort_controller/commands') >= 2, 30.0), \
            '\n'.join(p.output for p in procs)
        killed_ns = time.time_ns()
        controller.proc.kill()
        # The driver runs on until ZERO_HELD_S past the zero's deadline.
        until_ns = killed_ns + int((WATCH.command_timeout + WATCH.check_period + SLACK_S
                                    + ZERO_HELD_S) * 1e9)
        time.sleep(max(0.0, (until_ns - time.time_ns()) * 1e-9))
        log = rec.get('/effort_controller/commands')
    finally:
        if controller.alive():
            controller.proc.kill()
        controller.wait(5.0)
        codes = (watchdog.stop(), driver.stop())
        ros.close()
    outputs = '\n'.join(p.output for p in procs)
    assert codes == (0, 0), (codes, outputs)
    # The driver's own log of its reads (stamp, motor effort applied), a cycle each.
    with np.load(reads_path) as reads:
        motor = list(zip(reads['stamp_ns'].tolist(), reads['effort'].tolist()))
    assert motor and motor[-1][0] > until_ns, (motor[-1:], until_ns, outputs)

    # Controlled: the group's layout, and the error inside the bound after T1.
    assert commands, outputs
    # Commanding at the order of 1 kHz (loosely: > 300 Hz): counted in the driver's log, as
    # changes of the motor effort it applied in the last second before the kill.
    applied = [(t, e) for t, e in motor if killed_ns - 10**9 <= t < killed_ns]
    changes = sum(a[1] != b[1] for a, b in zip(applied, applied[1:]))
    assert changes > 300, (changes, len(applied), outputs)
    assert all(len(m.data) == 2 and m.data[0] == 0.0 for m in commands)
    assert all(math.isfinite(m.data[1]) and abs(m.data[1]) <= limit for m in commands)
    assert judged['error'].size > 100, (judged['error'].size, outputs)
    # Each step's error against the bound in force (the widened one while the torque
    # saturates).
    outside = outside_bound_in_force(judged, rho_inf)
    assert not outside, (outside[:5], outputs)

    # The controller's last command, and the watchdog's zeros (marked, all zero). Not
    # ordered by this test's receive times: two writers' samples may reach its lagging,
    # lossy reader in either order (a clean-clone run had the zeros first); the order that
    # matters, at the driver, is judged on the driver's stamps below.
    ours = [(t, m) for t, m in log if not _marked(m)]
    last = ours[-1][1]
    assert last.data[1] != 0.0
    marked = [m for _, m in log if _marked(m)]
    assert marked, outputs
    assert all(list(m.data) == [0.0, 0.0] for m in marked)
    # The watchdog's own measure of the age at which it zeroed: past command_timeout, and
    # within one check of it (plus slack).
    # (The zeroing line, with the age rounded to the ms; a status line rounds it to 0.1 s.
    # The watchdog zeros only once age > command_timeout, which rounded to the ms reads as
    # age >= command_timeout: a clean-clone CI printed exactly 0.100.)
    ages = [float(line.split('no command for ')[1].split(' s')[0])
            for line in watchdog.output.splitlines()
            if 'no command for' in line and '(command_timeout' in line]
    # (An earlier episode would be a controller stalled for command_timeout: the last one is
    # the kill's.)
    assert ages, watchdog.output
    assert WATCH.command_timeout <= ages[-1] <= WATCH.command_timeout + WATCH.check_period \
        + SLACK_S, ages

    # The driver: it held the last command after the controller died (JointGroupEffort
    # Controller's behaviour), until the zero; it applies the zero from then on, held.
    # Judged on the driver's log, not on this test's receive times.
    # The reads from shortly before the kill (the controller still commanding) on; the first
    # zero among them is the watchdog's.
    after = [(t, e) for t, e in motor if t > killed_ns - KILL_LEAD_NS]
    z0 = next((k for k, (_, e) in enumerate(after) if e == 0.0), None)
    assert z0, after[:5]
    # (Held: one of the last commands; the very last may die with the killed writer before
    # the driver has it.)
    held = after[z0 - 1][1]
    held_from = z0 - 1
    while held_from > 0 and after[held_from - 1][1] == held:
        held_from -= 1
    # (The dead controller's: applied from before the kill, or from a command in flight then,
    # which reaches the driver before the watchdog's zero can: within command_timeout. Beside
    # a CPU hog one arrived 34 ms after the kill.)
    assert held != 0.0 and after[held_from][0] <= killed_ns + WATCH.command_timeout * 1e9, \
        (held, after[held_from][0] - killed_ns)
    held_s = (after[z0][0] - after[held_from][0]) * 1e-9
    # From the read that first showed the last command to the one that first showed the
    # zero: at most the watchdog's age (checked above) plus the zero's transport and a
    # driver cycle (DRIVER_JITTER_S): the driver held the dead controller's command no
    # longer than that. (No lower bound here: the driver may take the last command later
    # than the watchdog did, which shortens the span; the watchdog's own age shows it
    # waited command_timeout.)
    assert held_s <= WATCH.command_timeout + WATCH.check_period + SLACK_S + DRIVER_JITTER_S, \
        held_s
    # After the first zero: a command of the dead controller delivered late (seen once: a
    # stretch of a last command 0.3 s after the kill) is what the watchdog's repeated zero
    # is for: no nonzero stretch outlasts repeat_period (plus a check and the slack); and
    # the driver ends at zero, held.
    runs, start = [], None
    for t, e in after[z0:]:
        if e != 0.0 and start is None:
            start = t
        elif e == 0.0 and start is not None:
            runs.append((t - start) * 1e-9)
            start = None
    assert start is None, 'the driver did not end at zero'
    cut = WATCH.repeat_period + WATCH.check_period + SLACK_S + DRIVER_JITTER_S
    assert all(r <= cut for r in runs), runs
    zero_from = len(after)
    while zero_from > 0 and after[zero_from - 1][1] == 0.0:
        zero_from -= 1
    assert len(after) - zero_from >= 20, after[-5:]
