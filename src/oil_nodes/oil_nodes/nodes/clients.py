"""Clients of the suite's services and actions, for scripts, tests and the demo.

Each call blocks (spinning the given executor) until the answer comes or the
timeout passes; a timeout raises TimeoutError naming what did not answer.

Why requests are sent again: Fast DDS drops a service response when the
server has not matched the client's response reader within 100 ms of the
request ("client will not receive response", ros2/rmw_fastrtps#467), and
nothing tells the client. ``wait_for_service`` only says that the client has
matched the server, not the reverse, so on a loaded machine a new client's
first call can go unanswered for ever. ``call`` sends an idempotent request
again until it is answered; ``wait_action_server`` makes a harmless round
trip before a goal is sent, since a goal must not be sent twice.
"""

from __future__ import annotations

import contextlib
import time
import uuid

import rclpy
from oil_msgs.action import Evaluate
from oil_msgs.srv import LoadPolicy, ResetSim
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.action import ActionClient
from rclpy.action.client import ClientGoalHandle
from rclpy.executors import SingleThreadedExecutor
from unique_identifier_msgs.msg import UUID


@contextlib.contextmanager
def client_node(name: str, domain_id: int | None = None):
    """An rclpy context of its own with one node and its executor: (node, executor), torn down after."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def wait_future(executor, future, timeout_s: float, what: str):
    """``executor=None``: another thread spins the node (a node's own worker calls out)."""
    deadline = time.monotonic() + timeout_s
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: no answer within {timeout_s:g} s")
        if executor is None:
            time.sleep(0.01)
        else:
            executor.spin_once(timeout_sec=0.05)
    return future.result()


def wait_service(client, timeout_s: float) -> None:
    if not client.wait_for_service(timeout_sec=timeout_s):
        raise TimeoutError(f"service {client.srv_name} did not appear within {timeout_s:g} s")


def _until_answered(executor, send, what: str, timeout_s: float, resend_s: float):
    """``send()`` returns a future; send again each ``resend_s`` until one is answered."""
    deadline = time.monotonic() + timeout_s
    while True:
        future = send()
        try:
            return wait_future(executor, future, max(min(resend_s, deadline - time.monotonic()), 0.01), what)
        except TimeoutError:
            future.cancel()  # forgets the request, so a late answer goes nowhere
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{what}: no answer within {timeout_s:g} s") from None


def call(executor, client, request, what: str, timeout_s: float = 30.0, resend_s: float = 3.0):
    """Wait for the service, call it; resent while unanswered, so only for requests that mean the same twice."""
    wait_service(client, timeout_s)
    return _until_answered(executor, lambda: client.call_async(request), what, timeout_s, resend_s)


def action_request(executor, client: ActionClient, send, timeout_s: float = 10.0):
    """``send()``, an action client's goal, result or cancel request: its future.

    rclpy's ActionClient registers a request's future only after sending it, and without a
    lock (ros2/rclpy#1123): a thread spinning the node meanwhile may take the answer first, and
    the call then raises ValueError ("list.remove(x): x not in list", seen here under load) or
    its future never completes. So a worker (``executor`` None: another thread spins the node)
    has the call made in that thread, where no answer can be taken while it runs."""
    if executor is not None:
        return send()
    task = client._node.executor.create_task(send)
    return wait_future(None, task, timeout_s, f"action {client._action_name}: sending a request")


def wait_action_server(executor, client: ActionClient, timeout_s: float = 30.0, resend_s: float = 3.0) -> None:
    """Wait until the action server answers this client.

    The round trip asks for the result of a goal that does not exist (answered
    at once with STATUS_UNKNOWN; it changes nothing). A server that has matched
    the result service's response reader has matched the goal service's too:
    rcl_action creates the goal client first, and a participant announces its
    readers to the others in order, over a reliable channel.
    """
    name = client._action_name
    if not client.wait_for_server(timeout_sec=timeout_s):
        raise TimeoutError(f"action {name} did not appear within {timeout_s:g} s")

    def probe():
        handle = ClientGoalHandle(client, UUID(uuid=list(uuid.uuid4().bytes)), None)
        return action_request(executor, client, handle.get_result_async, timeout_s)

    _until_answered(executor, probe, f"action {name}", timeout_s, resend_s)


def send_goal(executor, client: ActionClient, goal, feedback_callback=None, timeout_s: float = 30.0):
    """Send ``goal`` once the server answers; the goal handle (raises if refused)."""
    wait_action_server(executor, client, timeout_s)
    sent = action_request(executor, client, lambda: client.send_goal_async(goal, feedback_callback=feedback_callback),
                          timeout_s)
    handle = wait_future(executor, sent, timeout_s, f"action {client._action_name}: goal")
    if not handle.accepted:
        raise RuntimeError(f"action {client._action_name} refused the goal")
    return handle


class SimClient:
    """Talks to a running sim_bridge (node name ``name``)."""

    def __init__(self, node, executor, name: str = "/sim_bridge"):
        self.node, self.executor, self.name = node, executor, name
        self.reset_client = node.create_client(ResetSim, f"{name}/reset")
        self.evaluate_client = ActionClient(node, Evaluate, f"{name}/evaluate")

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        wait_service(self.reset_client, timeout_s)
        wait_action_server(self.executor, self.evaluate_client, timeout_s)

    def reset(self, seed: int | None = None, label: str = "", source: str = "", timeout_s: float = 10.0):
        """Not resent: a second reset would record an empty episode."""
        req = ResetSim.Request(use_seed=seed is not None, seed=seed or 0, label=label, source=source)
        return wait_future(self.executor, self.reset_client.call_async(req), timeout_s, f"{self.name}/reset")

    def evaluate(self, num_episodes: int, first_seed: int = 0, policy_id: str = "", max_episode_steps: int = 0,
                 command_timeout_s: float = 0.0, feedback=None, timeout_s: float = 600.0,
                 stall_s: float = 0.0, server_timeout_s: float = 30.0) -> Evaluate.Result:
        """The evaluation's result. ``stall_s`` > 0: a TimeoutError once no episode has ended for that
        long (a sim_bridge killed mid-evaluation answers nothing, and DDS notices it gone only
        after its lease, 20 s by default); ``server_timeout_s``: how long to wait for the server."""
        goal = Evaluate.Goal(policy_id=policy_id, num_episodes=num_episodes, first_seed=first_seed,
                             max_episode_steps=max_episode_steps, command_timeout_s=command_timeout_s)
        last = [time.monotonic()]

        def on_feedback(msg):
            last[0] = time.monotonic()
            if feedback:
                feedback(msg.feedback)

        handle = send_goal(self.executor, self.evaluate_client, goal, on_feedback, timeout_s=server_timeout_s)
        last[0] = time.monotonic()
        future = action_request(self.executor, self.evaluate_client, handle.get_result_async)
        what = f"{self.name}/evaluate"
        if stall_s <= 0:
            return wait_future(self.executor, future, timeout_s, what).result
        deadline = time.monotonic() + timeout_s
        while not future.done():
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"{what}: no answer within {timeout_s:g} s")
            if now - last[0] > stall_s:  # given up: a server that is alive after all must not go on with it
                action_request(self.executor, self.evaluate_client, handle.cancel_goal_async)
                self._until_done(future, 3.0)  # a live server lets go within ms; a retry then finds it free
                raise TimeoutError(f"{what}: no episode ended for {stall_s:g} s (is sim_bridge still running?)")
            self._until_done(future, 0.05)
        return future.result().result

    def _until_done(self, future, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            if self.executor is None:
                time.sleep(0.05)
            else:
                self.executor.spin_once(timeout_sec=0.05)

    def score_checkpoint(self, checkpoint: str, num_episodes: int, first_seed: int = 0,
                         policy_server: str = "/policy_server", stall_s: float = 0.0,
                         server_timeout_s: float = 30.0) -> float:
        """Swap ``checkpoint`` into a running policy_server, evaluate it; the normalized score."""
        policy_id = load_policy(self.node, self.executor, checkpoint, policy_server)
        res = self.evaluate(num_episodes, first_seed=first_seed, policy_id=policy_id, stall_s=stall_s,
                            server_timeout_s=server_timeout_s)
        if not res.success:
            raise RuntimeError(f"evaluating {checkpoint}: {res.message}")
        return res.result.normalized_score


def wait_active(node, executor, name: str = "/policy_server", timeout_s: float = 60.0) -> None:
    """Until lifecycle node ``name`` says it is active (its get_state answers only once it spins)."""
    from lifecycle_msgs.srv import GetState

    client = node.create_client(GetState, f"{name}/get_state")
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            left = deadline - time.monotonic()
            state = call(executor, client, GetState.Request(), f"{name}/get_state", max(left, 0.1)).current_state.label
            if state == "active":
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name}: {state}, not active, after {timeout_s:g} s")
            executor.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_client(client)


def load_policy(node, executor, checkpoint: str, name: str = "/policy_server", timeout_s: float = 60.0) -> str:
    """Swap ``checkpoint`` into a running policy_server; returns its policy id (raises if refused)."""
    client = node.create_client(LoadPolicy, f"{name}/load")
    try:
        res = call(executor, client, LoadPolicy.Request(checkpoint_path=str(checkpoint)), f"{name}/load", timeout_s)
    finally:
        node.destroy_client(client)
    if not res.success:
        raise RuntimeError(f"{name} refused {checkpoint}: {res.message}")
    return res.policy_id


def set_parameter(node, executor, target: str, name: str, value: str, timeout_s: float = 10.0) -> None:
    """Set a string parameter on node ``target`` (as `ros2 param set` does)."""
    client = node.create_client(SetParameters, f"{target}/set_parameters")
    try:
        param = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))
        res = call(executor, client, SetParameters.Request(parameters=[param]), f"{target}/set_parameters", timeout_s)
        if not res.results[0].successful:
            raise ValueError(f"{target}: parameter {name}={value!r} refused: {res.results[0].reason}")
    finally:
        node.destroy_client(client)
