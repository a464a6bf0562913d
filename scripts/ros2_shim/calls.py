"""ros2 param get|set, ros2 lifecycle get|set, ros2 service call, ros2 action send_goal."""

from __future__ import annotations

import sys
import time

import yaml

from ros2_shim.common import absolute_name, add_verbs, graph_node, wait_for
from ros2_shim.msgyaml import fill, to_yaml

SETTLE_S = 0.5  # see service_call
NODE_TIMEOUT_S = 20.0  # how long a node's services may take to be discovered (no daemon knows them already)


def add_commands(commands) -> None:
    verbs = add_verbs(commands, "param", "Various param related sub-commands")
    p = verbs.add_parser("get", help="Get parameter")
    p.add_argument("node_name", help="Name of the ROS node")
    p.add_argument("parameter_name", help="Name of the parameter")
    p.add_argument("--hide-type", action="store_true", help="Hide the type information")
    p.set_defaults(main=param_get)
    p = verbs.add_parser("set", help="Set parameter")
    p.add_argument("node_name", help="Name of the ROS node")
    p.add_argument("parameter_name", help="Name of the parameter")
    p.add_argument("value", help="Value of the parameter (YAML)")
    p.set_defaults(main=param_set)

    verbs = add_verbs(commands, "lifecycle", "Various lifecycle related sub-commands")
    p = verbs.add_parser("get", help="Get lifecycle state for one or more nodes")
    p.add_argument("node_name", help="Name of the ROS node")
    p.set_defaults(main=lifecycle_get)
    p = verbs.add_parser("set", help="Trigger lifecycle state transition")
    p.add_argument("node_name", help="Name of the ROS node")
    p.add_argument("transition", help="The lifecycle transition (e.g. configure, activate)")
    p.set_defaults(main=lifecycle_set)

    verbs = add_verbs(commands, "service", "Various service related sub-commands")
    p = verbs.add_parser("call", help="Call a service")
    p.add_argument("service_name", help="Name of the ROS service to call to (e.g. '/add_two_ints')")
    p.add_argument("service_type", help="Type of the ROS service (e.g. 'std_srvs/srv/Empty')")
    p.add_argument("values", nargs="?", default="{}", help="Values to fill the service request with in YAML format")
    p.set_defaults(main=service_call)

    verbs = add_verbs(commands, "action", "Various action related sub-commands")
    p = verbs.add_parser("send_goal", help="Send an action goal")
    p.add_argument("action_name", help="Name of the ROS action (e.g. '/fibonacci')")
    p.add_argument("action_type", help="Type of the ROS action (e.g. 'example_interfaces/action/Fibonacci')")
    p.add_argument("goal", nargs="?", default="{}", help="Goal request values in YAML format")
    p.add_argument("-f", "--feedback", action="store_true", help="Echo feedback messages for the goal")
    p.set_defaults(main=send_goal)


def _values(text: str, what: str) -> dict:
    try:
        return yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{what}: not YAML: {exc}") from None


def _node_call(node, executor, node_name: str, service: str, srv_type, request, resend: bool = True):
    """Call one of a node's own services; sent again while unanswered only where that is harmless."""
    from oil_nodes.nodes.clients import call, wait_future, wait_service

    name = f"{absolute_name(node_name)}/{service}"
    client = node.create_client(srv_type, name)
    try:
        wait_service(client, NODE_TIMEOUT_S)
    except TimeoutError:
        raise LookupError(f"Node not found: {absolute_name(node_name)} (no {name} service "
                          f"within {NODE_TIMEOUT_S:g} s)") from None
    if resend:
        return call(executor, client, request, name, NODE_TIMEOUT_S)
    settle(executor)
    return wait_future(executor, client.call_async(request), NODE_TIMEOUT_S, name)


def settle(executor) -> None:
    """Before a request that is sent only once, from a fresh client.

    "Ready" is this client's view. The server must also have matched this client's
    response reader, which Fast DDS announces separately; a server that has not
    within 100 ms of the request drops the response (ros2/rmw_fastrtps#467), and a
    request that need not be idempotent cannot be sent again. So discovery gets a
    moment to settle first."""
    until = time.monotonic() + SETTLE_S
    while time.monotonic() < until:
        executor.spin_once(timeout_sec=0.05)


def interface(name: str, kind: str, part: str):
    """The class of 'pkg/kind/Name' (or 'pkg/Name'), checked to be a service or action."""
    from oil_nodes.nodes.rosmsg import message_class

    if name.count("/") == 1:
        name = name.replace("/", f"/{kind}/")
    try:
        found = message_class(name)
    except (LookupError, ValueError):
        raise ValueError(f"The passed {kind} type is invalid: {name}") from None
    if not hasattr(found, part):
        raise ValueError(f"The passed type is not a {'service' if kind == 'srv' else 'action'}: {name}")
    return found


# --------------------------------------------------------------------------
# param

_LABELS = {"bool": "Boolean value is:", "integer": "Integer value is:", "double": "Double value is:",
           "string": "String value is:", "byte_array": "Byte values are:", "bool_array": "Boolean values are:",
           "integer_array": "Integer values are:", "double_array": "Double values are:",
           "string_array": "String values are:"}


def param_get(args) -> int:
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    with graph_node("param") as (node, executor):
        response = _node_call(node, executor, args.node_name, "get_parameters", GetParameters,
                              GetParameters.Request(names=[args.parameter_name]))
    if not response.values or response.values[0].type == ParameterType.PARAMETER_NOT_SET:
        print("Parameter not set.")
        return 1
    pvalue = response.values[0]
    kind = next(n[len("PARAMETER_"):].lower() for n in dir(ParameterType)
                if n.startswith("PARAMETER_") and getattr(ParameterType, n) == pvalue.type)
    value = parameter_value_to_python(pvalue)
    value = list(value) if kind.endswith("_array") else value
    print(value if args.hide_type else f"{_LABELS[kind]} {value}")
    return 0


def param_set(args) -> int:
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import get_parameter_value

    request = SetParameters.Request(parameters=[Parameter(name=args.parameter_name,
                                                          value=get_parameter_value(args.value))])
    with graph_node("param") as (node, executor):
        result = _node_call(node, executor, args.node_name, "set_parameters", SetParameters, request).results[0]
    message = ("Set parameter successful" if result.successful else "Setting parameter failed") + (
        f": {result.reason}" if result.reason else "")
    print(message, file=sys.stdout if result.successful else sys.stderr)
    return 0 if result.successful else 1


# --------------------------------------------------------------------------
# lifecycle

def lifecycle_get(args) -> int:
    from lifecycle_msgs.srv import GetState

    with graph_node("lifecycle") as (node, executor):
        state = _node_call(node, executor, args.node_name, "get_state", GetState, GetState.Request()).current_state
    print(f"{state.label} [{state.id}]")
    return 0


def lifecycle_set(args) -> int:
    from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions

    with graph_node("lifecycle") as (node, executor):
        available = _node_call(node, executor, args.node_name, "get_available_transitions",
                               GetAvailableTransitions, GetAvailableTransitions.Request()).available_transitions
        chosen = [t.transition for t in available
                  if args.transition in (t.transition.label, str(t.transition.id))]
        if not chosen:
            listed = "\n".join(f"- {t.transition.label} [{t.transition.id}]" for t in available)
            raise ValueError(f"Unknown transition requested, available ones are:\n{listed}")
        # A transition is not sent twice: a second 'configure' would be refused.
        response = _node_call(node, executor, args.node_name, "change_state", ChangeState,
                              ChangeState.Request(transition=chosen[0]), resend=False)
    if not response.success:
        print("Transitioning failed", file=sys.stderr)
        return 1
    print("Transitioning successful")
    return 0


# --------------------------------------------------------------------------
# service, action

def service_call(args) -> int:
    srv_type = interface(args.service_type, "srv", "Request")
    request = fill(srv_type.Request(), _values(args.values, "values"))
    name = absolute_name(args.service_name)
    with graph_node("service") as (node, executor):
        client = node.create_client(srv_type, name)
        wait_for(executor, client.service_is_ready, None, "waiting for service to become available...")
        settle(executor)
        print(f"requester: making request: {request!r}\n")
        future = client.call_async(request)
        wait_for(executor, lambda: future.done() or None, None)
        print(f"response:\n{future.result()!r}\n")
    return 0


_STATUS = {0: "UNKNOWN", 1: "ACCEPTED", 2: "EXECUTING", 3: "CANCELING", 4: "SUCCEEDED", 5: "CANCELED", 6: "ABORTED"}


def send_goal(args) -> int:
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient

    from oil_nodes.nodes.clients import wait_action_server, wait_future

    action_type = interface(args.action_type, "action", "Goal")
    goal = fill(action_type.Goal(), _values(args.goal, "goal"))
    name = absolute_name(args.action_name)
    with graph_node("action") as (node, executor):
        client = ActionClient(node, action_type, name)
        print("Waiting for an action server to become available...")
        wait_action_server(executor, client, timeout_s=float("inf"))
        print(f"Sending goal:\n     {to_yaml(goal)}")
        feedback = (lambda m: print(f"Feedback:\n    {to_yaml(m.feedback)}", flush=True)) if args.feedback else None
        handle = wait_future(executor, client.send_goal_async(goal, feedback_callback=feedback), float("inf"), name)
        if not handle.accepted:
            print("Goal was rejected.")
            return 1
        print(f"Goal accepted with ID: {bytes(handle.goal_id.uuid).hex()}\n", flush=True)
        try:
            result = wait_future(executor, handle.get_result_async(), float("inf"), name)
        except KeyboardInterrupt:
            print("Canceling goal...")
            wait_future(executor, handle.cancel_goal_async(), 10.0, name)
            print("Goal canceled.")
            raise
        print(f"Result:\n    {to_yaml(result.result)}")
        print(f"Goal finished with status: {_STATUS.get(result.status, result.status)}")
    return 0 if result.status == GoalStatus.STATUS_SUCCEEDED else 1
