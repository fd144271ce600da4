"""
A stand-in for a ros2_control system, shaped as ros2_control's stock pieces are.

    python ros2_control_driver.py READS.npz [PARAMS.yaml ...]

- **hardware**: the simulated flexible joint (:class:`fj_control.sim.plant.FlexibleJointPlant`
  with the params files' ``plant`` entry) integrated over the real elapsed time of each
  cycle (steady clock), a cycle per ms, in the controller manager's order: read (publish the
  state), update (take the newest command), write (apply it over the next cycle);
- **joint_state_broadcaster**: ``/joint_states`` with every joint of the hardware, in the
  hardware's order (:data:`JOINTS`, an extra joint first), every interface of every joint,
  NaN where a joint has none (the link has no effort interface, the wrist no velocity),
  stamped with the system clock at the read;
- **effort_controllers/JointGroupEffortController** (controller ``effort_controller``,
  ``joints`` :data:`GROUP`): std_msgs/Float64MultiArray on ``/effort_controller/commands``,
  ``data`` ordered like ``joints``; a message of another size is rejected (logged, as the
  controller does); the last accepted command is held forever (ros2_controllers#95), zero
  before the first.

Like ros2_control_node's update thread, the process runs SCHED_FIFO at priority
:data:`PRIORITY` when it may (every thread: it sets the policy before rclpy creates any).
Its cycle costs what a C++ driver's would not, and it shares two cores with the graph, so it
spends little: the plant's written-out RK4 and rclpy's EventsExecutor.
Stops on SIGINT/SIGTERM; prints a summary line (commands accepted and rejected, cycles) and
saves its reads to READS.npz (``stamp_ns``, ``effort``: a cycle each, the stamp and the motor
effort applied), as a hardware log has them. A test judges the driver by that log, not by
what a reader sharing two cores with the graph happened to receive of ``/joint_states``.
"""

import math
import os
import signal
import sys
import time

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.experimental import EventsExecutor
from rclpy.qos import qos_profile_system_default
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from fj_control.config.schema import load_node
from fj_control.sim.plant import FlexibleJointPlant

#: The hardware's joints in its own order: an extra (a wrist), the motor, the link.
JOINTS = ['wrist_joint', 'fj_motor', 'fj_link']
#: The effort controller's ``joints`` parameter: the wrist and the motor, in this order.
GROUP = ['wrist_joint', 'fj_motor']
CYCLE_S = 0.001
#: RK4 sub-step, s (the plant's own: 4 per 1 ms period).
SUBSTEP_S = 0.00025
#: ros2_control's controller manager default real-time priority.
PRIORITY = 50


def main():
    reads_path, files = sys.argv[1], sys.argv[2:]
    reads = []
    groups = load_node(files, 'plant')
    plant = FlexibleJointPlant(groups['plant'], groups['link_disturbance'],
                               groups['motor_disturbance'])
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    except PermissionError:
        pass  # an ordinary process, as a driver without the privilege runs
    rclpy.init()
    node = rclpy.create_node('ros2_control_driver')
    pub = node.create_publisher(JointState, '/joint_states', qos_profile_system_default)
    held = [0.0] * len(GROUP)
    counts = {'accepted': 0, 'rejected': 0, 'cycles': 0}
    motor = GROUP.index('fj_motor')

    def on_commands(msg):
        if len(msg.data) != len(GROUP):
            counts['rejected'] += 1
            node.get_logger().error(f'commands of size {len(msg.data)}, joints '
                                    f'{len(GROUP)}: ignored')
            return
        held[:] = list(msg.data)
        counts['accepted'] += 1

    node.create_subscription(Float64MultiArray, '/effort_controller/commands', on_commands,
                             qos_profile_system_default)
    state = {'last': time.monotonic(), 'applied': 0.0, 't': 0.0}

    def cycle():
        now = time.monotonic()
        dt = min(now - state['last'], 0.05)  # a stall longer than 50 ms is not simulated
        state['last'] = now
        if dt > 0.0:
            tau = state['applied']
            plant.state = plant.advance(state['t'], plant.state, dt, tau,
                                        max(1, math.ceil(dt / SUBSTEP_S)))
            state['t'] += dt
        # read: the state as joint_state_broadcaster publishes it
        q, qd, th, thd = plant.state
        msg = JointState()
        stamp = node.get_clock().now()
        msg.header.stamp = stamp.to_msg()
        reads.append((stamp.nanoseconds, state['applied']))
        msg.name = JOINTS
        msg.position = [0.0, th, q]
        msg.velocity = [math.nan, thd, qd]
        msg.effort = [0.0, state['applied'], math.nan]
        pub.publish(msg)
        # update + write: the command held is applied over the next cycle
        state['applied'] = held[motor]
        counts['cycles'] += 1

    node.create_timer(CYCLE_S, cycle, clock=Clock(clock_type=ClockType.STEADY_TIME))
    stop = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.append(True))
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while not stop:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        print(f'driver: {counts["accepted"]} commands accepted, {counts["rejected"]} '
              f'rejected, {counts["cycles"]} cycles; holding {held}', flush=True)
        stamps, efforts = zip(*reads) if reads else ((), ())
        np.savez(reads_path, stamp_ns=np.array(stamps, dtype=np.int64),
                 effort=np.array(efforts, dtype=np.float64))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
