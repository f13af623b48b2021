"""loop_closure_lifecycle_node: the loop-closure node as a managed (lifecycle) node, on the same detector code.

    configure   load the model and the keyframe database; create the publishers and the services
    activate    subscribe `points` (and `odom`, camera topics), start the worker and /diagnostics
    deactivate  unsubscribe, finish the scan in hand, stop the worker, save the database
    cleanup     destroy publishers and services, release the model and the database
    shutdown    from any state: stop, save, release; then the process exits

Parameters are declared at start (so they can be set before configure); those that fix the database are read-only.
A configure that cannot load the model or the database fails with the reason logged and leaves the node
unconfigured. Ctrl-C or SIGTERM saves as shutdown does.

    loop_closure_lifecycle_node --ros-args -p database_path:=map.lprdb
    ros2 lifecycle set /loop_closure_lifecycle_node configure
    ros2 lifecycle set /loop_closure_lifecycle_node activate
"""

from __future__ import annotations

import sys
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from lpr_core.errors import LprError
from lpr_ros.node_core import LoopClosureCore, run_node

NODE_NAME = "loop_closure_lifecycle_node"


class LoopClosureLifecycleNode(LifecycleNode):
    """Lifecycle transitions mapped onto LoopClosureCore's stages (module docstring)."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True, **node_kwargs)
        self.core = LoopClosureCore(self)
        self.configured = self.active = self.finalized = False
        self.save_failed = False
        self.get_logger().info("unconfigured: waiting for the configure transition")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.core.configure()
        except LprError as exc:
            self.get_logger().error(f"configure failed: {exc}")
            self.core.cleanup()
            return TransitionCallbackReturn.FAILURE
        self.configured = True
        self.get_logger().info(f"configured: {self.core.describe(listening=False)}")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.core.activate()
        self.active = True
        self.get_logger().info(f"active: listening on {self.resolve_topic_name('points')}")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.save_failed |= not self.core.deactivate()  # stopped either way; a failed save is logged and counted
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.core.cleanup()
        self.configured = False
        self.get_logger().info("cleaned up: model and database released")
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.finish()
        self.finalized = True
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"error in state {state.label}: releasing the detector")
        self.finish()
        return TransitionCallbackReturn.SUCCESS

    def finish(self) -> bool:
        """Stop (if active), save (if configured) and release; False when this or an earlier save failed."""
        if self.active:
            self.save_failed |= not self.core.deactivate()
            self.active = False
        elif self.configured:
            self.save_failed |= not self.core.save_on_exit()
        if self.configured:
            self.core.cleanup()
            self.configured = False
        return not self.save_failed


def main(argv: list[str] | None = None) -> int:
    return run_node(LoopClosureLifecycleNode, NODE_NAME, argv)


if __name__ == "__main__":
    sys.exit(main())
