"""
One end of a discovery check: talk on a topic, or listen until a message arrives.

    python peer_probe.py talk|listen|count SECONDS [PERIOD]

``talk`` publishes std_msgs/String on ``fj_peer_probe`` every PERIOD seconds (default 0.05)
for SECONDS; ``listen`` exits 0 as soon as one arrives (printing ``received``), 3 if none came
within SECONDS; ``count`` listens for SECONDS and prints ``received N``. The DDS settings
(domain, discovery range, static peers, transport) are the environment's. Used by
test_deployment.py, one process per emulated host.
"""

import sys
import time

import rclpy
from std_msgs.msg import String

TOPIC = 'fj_peer_probe'


def main():
    role, seconds = sys.argv[1], float(sys.argv[2])
    period = float(sys.argv[3]) if len(sys.argv) > 3 else 0.05
    rclpy.init()
    node = rclpy.create_node(f'peer_probe_{role}')
    got = []
    if role == 'talk':
        pub = node.create_publisher(String, TOPIC, 10)
    else:
        node.create_subscription(String, TOPIC, got.append, 10)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end and (role == 'count' or not got):
            if role == 'talk':
                pub.publish(String(data='hello'))
            rclpy.spin_once(node, timeout_sec=period)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if role == 'count':
        print('received', len(got), flush=True)
    elif got:
        print('received', flush=True)
    return 0 if role in ('talk', 'count') or got else 3


if __name__ == '__main__':
    sys.exit(main())
