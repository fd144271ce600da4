"""
Command watchdog: zero effort on a driver's command topic once the commands stop.

ros2_control's effort_controllers/JointGroupEffortController holds the last command it got
forever (ros2_controllers#95), and its std_msgs/Float64MultiArray carries no stamp: if the
controller process dies, stalls or loses its link, the joint goes on receiving the last
torque. This node sits beside such a driver and watches its command topic
(``command_topic``, in the layout ``command_type`` names, the controller's
``command_outputs`` kinds): when no new command has come for ``command_timeout``, it
publishes zero effort on that topic (every joint of ``joints`` 0), then again every
``repeat_period`` while the commands stay away (a driver restarted meanwhile, a best-effort
zero lost), until a command comes again.

- Every message on the topic except the watchdog's own zeros is a command: its arrival
  (steady clock) restarts the timeout. The zeros are marked
  (:data:`fj_control.ros.command_outputs.WATCHDOG_MARK` as the Float64MultiArray's first
  dimension label or the JointState's frame_id, which the drivers ignore); a Float64 has no
  room for a mark, so there a 0.0 is taken for a zero (zero after zero changes nothing).
- Armed by the first command: before any, nothing is published (there is nothing held yet,
  and a controller still starting is not fought).
- The zero goes out between ``command_timeout`` and ``command_timeout + check_period``
  after the last command arrived, plus its delivery.

Limits: it is a process on a machine. It cannot help when that machine stops, when its
link to the driver or DDS stops (run it on the driver's machine, in a process of its own,
never composed with the controller), when the driver itself stops listening, or against a
controller that keeps sending wrong but fresh commands. Where the hardware has a command
timeout of its own, that stays the last line.
"""

from __future__ import annotations

import time
from typing import Any, NoReturn

from fj_control.ros.base import FjNode
from fj_control.ros.command_outputs import make_adapter
from fj_control.ros.endpoints import subscription
from fj_control.ros.health import Diagnostics, OK, WARN
from fj_control.ros.runtime import main as node_main


class CommandWatchdogNode(FjNode):
    """Zero effort on a driver's command topic when no fresh command has come for a while."""

    NODE_NAME = 'command_watchdog'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        g = self.params.groups
        shell, loop = g['shell'], g['loop']
        self.topic = shell.command_topic
        # The zero is the controller's own adapter for that layout, publishing 0 N m.
        self.adapter = make_adapter(self, shell.command_type, shell.command_topic,
                                    shell.joints, loop.motor_joint)
        self.sub = subscription(self, self.adapter.msg_type, shell.command_topic,
                                self._on_command)
        self.last_command_at: float | None = None
        self.stale = False
        self.zero_at = 0.0
        self.commands = 0
        self.own = 0
        self.zeros = 0
        self.episodes = 0
        self.timer = self.create_timer(shell.check_period, self._check)
        self.diagnostics = Diagnostics(self, loop.diagnostics_period, self._status, None,
                                       hardware_id=loop.motor_joint)
        self.get_logger().info(
            f'watching {self.sub.topic_name} ({shell.command_type}, joints '
            f'{self.adapter.joints}): zero effort after {shell.command_timeout:g} s without '
            'a command')

    @property
    def shell(self) -> Any:
        """The shell parameters in force."""
        return self.params.groups['shell']

    def _on_command(self, msg: Any) -> None:
        if self.adapter.is_marked(msg):
            self.own += 1
            return
        self.commands += 1
        self.last_command_at = time.monotonic()
        if self.stale:
            self.stale = False
            self.get_logger().info(f'{self.topic}: commands again; watchdog zeros stopped')

    def _check(self) -> None:
        last = self.last_command_at
        if last is None:
            return
        now = time.monotonic()
        shell = self.shell
        age = now - last
        if age <= shell.command_timeout:
            return
        if not self.stale:
            self.stale = True
            self.episodes += 1
            self.get_logger().warning(
                f'{self.topic}: no command for {age:.3f} s (command_timeout '
                f'{shell.command_timeout:g} s): publishing zero effort')
            self._zero(now)
        elif shell.repeat_period > 0.0 and now - self.zero_at >= shell.repeat_period:
            self._zero(now)

    def _zero(self, now: float) -> None:
        msg = self.adapter.msg_type()
        self.adapter.fill(msg, 0.0, self.get_clock().now().nanoseconds)
        self.adapter.mark(msg)
        self.adapter.pub.publish(msg)
        self.zero_at = now
        self.zeros += 1

    def _status(self) -> tuple[int, str, dict]:
        values = {'commands': self.commands, 'zeros_published': self.zeros,
                  'stale_episodes': self.episodes, 'stale': self.stale}
        if self.last_command_at is None:
            return WARN, 'no command yet (not armed)', values
        if self.stale:
            age = time.monotonic() - self.last_command_at
            return WARN, f'no command for {age:.1f} s: zero effort published', values
        return OK, 'commands fresh', values

    def report(self) -> str:
        """Summarise commands seen and zeros published."""
        return (f'{self.commands} commands seen, {self.episodes} times stale, {self.zeros} '
                'zeros published')


def main(args=None) -> NoReturn:
    """Entry point of the ``command_watchdog`` executable."""
    node_main(CommandWatchdogNode, args)
