"""
Record the controller's performance rows and print them as JSON: a recorder below the graph.

    python topic_dump.py SECONDS READY_FILE

Records ``controller/performance`` (std_msgs/Float64MultiArray batches, a row per step:
:data:`fj_control.config.topics.PERFORMANCE_COLUMNS`) until SECONDS have passed or
SIGINT/SIGTERM comes, whichever is first; prints ``{"columns": [...], "rows": [[...], ...]}``
on stdout at the end, and creates READY_FILE once it is subscribed (a graph started after
that loses nothing to its start-up). Used by test_nodes_freerun.py as a separate process at
SCHED_FIFO priority :data:`PRIORITY` when the machine allows it
(node_harness.OBSERVER_PRIORITY, which says why: ordinary load cannot starve the instrument,
the real-time graph always preempts it; niced to +19 instead, it once had not finished
importing rclpy 6 s into the run).
"""

import json
import os
from pathlib import Path
import signal
import sys
import time

import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from fj_control.config.topics import PERFORMANCE_COLUMNS, PERFORMANCE_TOPIC

#: SCHED_FIFO priority of the dump's spinning thread (its DDS threads one above):
#: node_harness.OBSERVER_PRIORITY.
PRIORITY = 10


def main():
    seconds, ready = float(sys.argv[1]), Path(sys.argv[2])
    # The DDS threads (created with the node, inheriting its policy) one priority above
    # this spinning thread, which must not keep them from the sockets (node_harness.Ros).
    def become(priority):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            pass  # an ordinary process: it competes with the load like any other
    become(PRIORITY + 1)
    rclpy.init()
    node = rclpy.create_node('topic_dump')
    become(PRIORITY)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE)
    # Serialized messages, deserialized at the end (node_harness.Ros: what a message costs
    # the dump decides whether it keeps up below the graph).
    raw = []
    node.create_subscription(Float64MultiArray, PERFORMANCE_TOPIC,
                             lambda m: raw.append((time.monotonic(), m)), qos, raw=True)
    executor = EventsExecutor()
    executor.add_node(node)
    stop = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.append(signum))
    ready.touch()
    end = time.monotonic() + seconds
    while time.monotonic() < end and not stop:
        executor.spin_once(timeout_sec=0.05)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    width = len(PERFORMANCE_COLUMNS)
    rows = []
    for _, data in raw:
        msg = deserialize_message(data, Float64MultiArray)
        assert msg.layout.dim[1].label == ','.join(PERFORMANCE_COLUMNS), msg.layout.dim[1]
        values = list(msg.data)
        rows.extend(values[i:i + width] for i in range(0, len(values), width))
    json.dump({'columns': list(PERFORMANCE_COLUMNS), 'rows': rows}, sys.stdout)


if __name__ == '__main__':
    main()
