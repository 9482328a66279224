"""The page's requests sent on to the services, each as the message the scripted operators send.

Blocking (a request waits for its Reply): the server runs these on worker threads.
"""

from __future__ import annotations

from common.messages import Reply
from common.node import Node
from local_site.console.config import ConsoleConfig
from local_site.console.inbound import ServiceRequest
from local_site.robot_client import RobotClient


class Actions:
    def __init__(self, node: Node, robot: RobotClient, config: ConsoleConfig) -> None:
        self.node, self.robot, self.config = node, robot, config
        # The console is a second set of the handheld device's four buttons: the teaching
        # service takes presses from either the same way.
        self._buttons_out = node.publisher(node.keys.imu_buttons)

    def run(self, request: ServiceRequest) -> list[Reply]:
        """Send one request; every answer (the stop key has two repliers), or why there is none."""
        keys, msg, c = self.node.keys, request.message, self.config
        if request.kind == "edit":
            return [self.node.request(keys.teach_edit, msg, timeout_s=c.edit_timeout_s)]
        if request.kind == "teach":
            return [self.node.request(keys.teach_command, msg, timeout_s=c.command_timeout_s)]
        if request.kind == "task":
            return [self.node.request(keys.planning_task, msg, timeout_s=c.command_timeout_s)]
        if request.kind == "register":
            return [self.node.request(keys.registration_run, msg, timeout_s=c.request_timeout_s)]
        if request.kind == "gripper":  # blocks until the driver answers (retried while unanswered)
            return [self.robot.gripper(msg.command)]
        if request.kind == "stop":
            replies = self.robot.stop(reason=msg.reason, timeout_s=c.stop_timeout_s)
            return replies or [Reply(ok=False, reason="no answer: no service on the remote site answered the stop")]
        self._buttons_out.put(msg)  # "button": published, answered by the path's speed and status
        return [Reply(ok=True, reason=f"pressed {', '.join(msg.pressed)}")]
