"""
A small stand-in for the ``ros2`` command line, for machines without ros2cli.

``python -m wirebonder_ff.cli call /ilc_learner/run_ilc``
    call a std_srvs/Trigger service and print its reply (``ros2 service call``);
``python -m wirebonder_ff.cli param get /controller feedforward.phi``
``python -m wirebonder_ff.cli param set /controller task.accelerations '[20.0, 40.0]'``
    get or set a parameter (``ros2 param get/set``; the value is YAML);
``python -m wirebonder_ff.cli echo /tracking_error --count 5``
    print messages of a std_msgs/Float64, diagnostics or String topic
    (``ros2 topic echo``).

It talks to the nodes with rclpy on the caller's ``ROS_DOMAIN_ID`` (with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), exactly like the ROS 2 tools.
"""

import argparse
import os
import sys

import yaml

__all__ = ['main']

_TOPIC_TYPES = {'diagnostics': ('diagnostic_msgs.msg', 'DiagnosticArray'),
                'progress': ('std_msgs.msg', 'String')}


def _wait(node, future, timeout):
    import rclpy
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError(f'no answer within {timeout:g} s')
    return future.result()


def _call(node, name, timeout):
    from std_srvs.srv import Trigger
    client = node.create_client(Trigger, name)
    if not client.wait_for_service(timeout_sec=10.0):
        raise TimeoutError(f'service {name} is not available')
    resp = _wait(node, client.call_async(Trigger.Request()), timeout)
    print(f'success: {str(resp.success).lower()}\n{resp.message}')
    return 0 if resp.success else 1


def _param(node, action, target, name, value, timeout):
    from rcl_interfaces.srv import GetParameters, SetParameters

    from .nodes.parameters import parameter_message, parameter_value
    if action == 'get':
        client = node.create_client(GetParameters, f'{target}/get_parameters')
        if not client.wait_for_service(timeout_sec=10.0):
            raise TimeoutError(f'{target} is not available')
        resp = _wait(node, client.call_async(GetParameters.Request(names=[name])), timeout)
        if not resp.values or resp.values[0].type == 0:
            print(f'Parameter not set: {name}')
            return 1
        print(f'Parameter value is: {parameter_value(resp.values[0])}')
        return 0
    parsed = yaml.safe_load(value)
    client = node.create_client(SetParameters, f'{target}/set_parameters')
    if not client.wait_for_service(timeout_sec=10.0):
        raise TimeoutError(f'{target} is not available')
    req = SetParameters.Request(parameters=[parameter_message(name, parsed)])
    result = _wait(node, client.call_async(req), timeout).results[0]
    print('Set parameter successful' if result.successful
          else f'Setting parameter failed: {result.reason}')
    return 0 if result.successful else 1


def _echo(node, topic, count, timeout):
    import importlib

    import rclpy
    module, cls = _TOPIC_TYPES.get(topic.rstrip('/').split('/')[-1], ('std_msgs.msg',
                                                                      'Float64'))
    msg_type = getattr(importlib.import_module(module), cls)
    seen = []

    def show(msg):
        seen.append(msg)
        if hasattr(msg, 'data'):
            print(f'data: {msg.data}\n---')
        else:
            for status in msg.status:
                print(f'{status.name} [{status.message}]')
                for kv in status.values:
                    print(f'  {kv.key}: {kv.value}')
            print('---')

    node.create_subscription(msg_type, topic, show, 10)
    import time
    end = time.monotonic() + timeout
    while len(seen) < count and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    return 0 if seen else 1


def main(argv=None):
    """Run one command; return its exit code."""
    parser = argparse.ArgumentParser(prog='wirebonder_ff.cli', description=__doc__.split(
        '\n')[1])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--timeout', type=float, default=600.0, help='seconds to wait')
    sub = parser.add_subparsers(dest='command', required=True)
    p_call = sub.add_parser('call', help='call a std_srvs/Trigger service', parents=[common])
    p_call.add_argument('service')
    p_param = sub.add_parser('param', help='get or set a parameter', parents=[common])
    p_param.add_argument('action', choices=('get', 'set'))
    p_param.add_argument('node')
    p_param.add_argument('name')
    p_param.add_argument('value', nargs='?')
    p_echo = sub.add_parser('echo', help='print messages of a topic', parents=[common])
    p_echo.add_argument('topic')
    p_echo.add_argument('--count', type=int, default=10)
    args = parser.parse_args(argv)
    if args.command == 'param' and args.action == 'set' and args.value is None:
        parser.error('param set needs a value')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    rclpy.init()
    node = rclpy.create_node('wirebonder_ff_cli')
    try:
        if args.command == 'call':
            return _call(node, args.service, args.timeout)
        if args.command == 'param':
            return _param(node, args.action, args.node, args.name, args.value, args.timeout)
        return _echo(node, args.topic, args.count, args.timeout)
    except TimeoutError as err:
        print(f'error: {err}', file=sys.stderr)
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
