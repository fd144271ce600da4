"""
What every node of the control loop is: a ``Node`` with its schema's parameters and health.

A node shell subclasses :class:`FjNode`, names itself in ``NODE_NAME`` (its entry in
:data:`fj_control.config.schema.REGISTRY`) and overrides :meth:`FjNode.on_parameters_changed`
and :meth:`FjNode.report` where it has something to do. :func:`fj_control.ros.runtime.spin_nodes`
relies on exactly these members.

A managed node (estimator, controller, trajectory) subclasses :class:`ManagedNode` instead:
the ROS 2 node lifecycle of ``rclpy.lifecycle`` (unconfigured -> inactive -> active ->
inactive -> ...; the ``lifecycle_msgs`` services that ``ros2 lifecycle`` calls), with the
node's own work in :meth:`ManagedNode.configure`, :meth:`ManagedNode.activate`,
:meth:`ManagedNode.deactivate` and :meth:`ManagedNode.cleanup`. With its ``autostart``
parameter (default true) :func:`fj_control.ros.runtime.spin_nodes` configures and activates
it as soon as it exists, so that ``ros2 run`` needs no lifecycle manager.
"""

from __future__ import annotations

from typing import Any, ClassVar

from lifecycle_msgs.srv import ChangeState
from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.task import Future

from fj_control.config.schema import LoopParams
from fj_control.ros.parameters import SchemaParameters


class FjNode(Node):
    """
    Base of the plant, estimator, controller and trajectory nodes.

    Attributes
    ----------
    params
        The node's parameters and their params dataclasses (:class:`SchemaParameters`).
    timing
        The loop-timing telemetry (:func:`fj_control.ros.health.node_health`), or None; it
        is flushed at shutdown.
    done
        A future that ends the process's spin when complete (the lockstep plant with an
        ``end_time``), or None.

    """

    NODE_NAME: ClassVar[str] = ''

    def __init__(self, **kwargs: Any) -> None:
        if not self.NODE_NAME:
            raise TypeError(f'{type(self).__name__} must set NODE_NAME')
        super().__init__(self.NODE_NAME, **kwargs)
        self.timing: Any = None
        self.done: Future | None = None
        #: Loop timers the process's spin loop may pace itself (:mod:`fj_control.ros.pacing`).
        self.paced_timers: list[Any] = []
        self.params = SchemaParameters(self, self.NODE_NAME, self.on_parameters_changed)

    def pace(self, timer: Any) -> Any:
        """Mark ``timer`` as this node's loop timer, for the spin loop to pace; return it."""
        self.paced_timers.append(timer)
        return timer

    @property
    def loop(self) -> LoopParams:
        """Return the loop parameters in force (they may change at run time)."""
        return self.params.groups['loop']

    def on_parameters_changed(self, changed: set[str], old: dict[str, Any],
                              new: dict[str, Any]) -> None:
        """
        Apply an accepted parameter change (nothing by default).

        ``changed`` names the groups whose dataclass differs; ``old`` and ``new`` map every
        group to its dataclass before and after.
        """

    def telemetry_batches(self) -> list[Any]:
        """Return the batched telemetry flushed at shutdown: the loop timing, and a subclass's."""
        return [self.timing] if self.timing is not None else []

    def report(self) -> str | None:
        """Return the summary logged when the node ends (None: nothing to say)."""
        return None


class ManagedNode(LifecycleNodeMixin, FjNode):
    """
    A :class:`FjNode` under the ROS 2 node lifecycle (``rclpy.lifecycle``).

    The node's entities (publishers, subscriptions, timers, services) exist from the start, so
    that the topic graph does not change with the state; what the state changes is what the
    node does with them, which each subclass documents. Its hooks run in the transitions:
    :meth:`configure` (unconfigured -> inactive), :meth:`activate` (inactive -> active),
    :meth:`deactivate` (active -> inactive, and on shutdown or error from active) and
    :meth:`cleanup` (inactive -> unconfigured). A hook that returns a string refuses the
    transition with that reason (FAILURE: the state stays); one that raises is an error
    (rclpy's ERROR: logged, then unconfigured). ``lifecycle`` is the state's label.

    Attributes
    ----------
    lifecycle
        ``unconfigured``, ``inactive``, ``active`` or ``finalized``.
    transitions
        Completed transitions so far.

    """

    def __init__(self, **kwargs: Any) -> None:
        FjNode.__init__(self, **kwargs)
        LifecycleNodeMixin.__init__(self, enable_communication_interface=True)
        self.lifecycle = 'unconfigured'
        self.transitions = 0
        self._guard_change_state()

    def _guard_change_state(self) -> None:
        """
        Answer a ChangeState request for a transition not available now with success false.

        rclpy (Jazzy) raises RCLError out of its ChangeState service callback for a transition
        id the current state does not have (``ros2 lifecycle set`` checks the available ones
        first; a plain service call does not), and the executor raises it out of the spin: one
        bad request would end the node's process. The guard wraps the service's callback (the
        mixin's ``_service_change_state``; test_lifecycle pins it).
        """
        service = self._service_change_state
        serve = service.callback

        def guarded(request: ChangeState.Request, response: ChangeState.Response
                    ) -> ChangeState.Response:
            try:
                return serve(request, response)
            except Exception as exc:  # rclpy's RCLError, not public; the hooks never raise
                t = request.transition
                self.get_logger().warning(
                    f'lifecycle: transition {t.id} {t.label!r} refused in state '
                    f'{self.lifecycle}: {exc}')
                response.success = False
                return response

        service.callback = guarded

    @property
    def active(self) -> bool:
        """Return True in the active state."""
        return self.lifecycle == 'active'

    @property
    def autostart(self) -> bool:
        """Return the ``autostart`` parameter: configure and activate at start-up."""
        return bool(self.params.groups['shell'].autostart)

    # --- the node's work in each transition (nothing by default) ----------------------------

    def configure(self) -> str | None:
        """Prepare to run from the parameters in force (unconfigured -> inactive)."""
        return None

    def activate(self) -> str | None:
        """Start the node's work (inactive -> active)."""
        return None

    def deactivate(self) -> str | None:
        """Stop the node's work (active -> inactive)."""
        return None

    def cleanup(self) -> str | None:
        """Drop what configure prepared (inactive -> unconfigured)."""
        return None

    # --- rclpy's transition callbacks -------------------------------------------------------

    def _run(self, name: str, hook: Any, goal: str) -> TransitionCallbackReturn:
        try:
            refused = hook()
        except Exception as exc:  # rclpy would turn it into ERROR without a word
            self.get_logger().error(f'lifecycle: {name} failed: {exc!r}')
            return TransitionCallbackReturn.ERROR
        if refused:
            self.get_logger().warning(f'lifecycle: {name} refused: {refused}')
            return TransitionCallbackReturn.FAILURE
        self.lifecycle = goal
        self.transitions += 1
        self.get_logger().info(f'lifecycle: {name} done, now {goal}')
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run('configure', self.configure, 'inactive')

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run('activate', self.activate, 'active')

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run('deactivate', self.deactivate, 'inactive')

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._run('cleanup', self.cleanup, 'unconfigured')

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.lifecycle == 'active':
            self.deactivate()
        return self._run('shutdown', lambda: None, 'finalized')

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        # A transition raised: stop the work (deactivate, cleanup) and go back to
        # unconfigured, from where the node can be configured again.
        hooks = [self.deactivate] if self.lifecycle == 'active' else []
        for hook in [*hooks, self.cleanup]:
            try:
                hook()
            except Exception as exc:
                self.get_logger().error(f'lifecycle: {hook.__name__} after an error failed: '
                                        f'{exc!r}')
        self.lifecycle = 'unconfigured'
        return TransitionCallbackReturn.SUCCESS

    def start(self) -> bool:
        """Configure and activate (what ``autostart`` does); return True if now active."""
        if self.lifecycle == 'unconfigured':
            self.trigger_configure()
        if self.lifecycle == 'inactive':
            self.trigger_activate()
        return self.active
