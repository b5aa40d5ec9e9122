"""Tests of the ROS test harness: private domains, child environments, process clean-up."""

import os
import sys
import time

import pytest
import ros_harness
from wirebonder_ff import processes
import yaml

# A child that answers every std_msgs/String on 'ping' with 'pong:<data>' on 'pong'.
ECHO_CHILD = r"""
import rclpy
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import String

rclpy.init()
node = rclpy.create_node('harness_echo')
pub = node.create_publisher(String, 'pong', 10)
node.create_subscription(
    String, 'ping', lambda m: pub.publish(String(data='pong:' + m.data)), 10)
print('ready', node.get_name(), flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
except Exception:  # rclpy's SIGINT handler may shut the context down mid-wait
    if rclpy.ok():
        raise
print('clean exit', flush=True)
"""

# A child that ignores SIGINT and SIGTERM, so only SIGKILL ends it.
STUBBORN_CHILD = r"""
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print('ready', flush=True)
while True:
    time.sleep(1)
"""


def _gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_domain_ids_are_unique_and_in_range():
    ids = [ros_harness.allocate_domain_id() for _ in range(5)]
    try:
        assert len(set(ids)) == len(ids)
        assert all(ros_harness.DOMAIN_ID_MIN <= i <= ros_harness.DOMAIN_ID_MAX for i in ids)
    finally:
        for i in ids:
            ros_harness.release_domain_id(i)


def test_ros_env():
    env = ros_harness.ros_env(42, base={'AMENT_PREFIX_PATH': '/opt/x', 'ROS_LOCALHOST_ONLY': '1'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == '42'
    assert env['PYTHONUNBUFFERED'] == '1'
    assert 'ROS_LOCALHOST_ONLY' not in env
    assert env['AMENT_PREFIX_PATH'].split(os.pathsep) == [
        str(ros_harness.INSTALL_PREFIX), sys.prefix, '/opt/x']


def test_ros_environment_keeps_a_given_domain_and_log_dir():
    env = processes.ros_environment(base={'ROS_DOMAIN_ID': '7', 'ROS_LOG_DIR': '/tmp/x'})
    assert env['ROS_DOMAIN_ID'] == '7' and env['ROS_LOG_DIR'] == '/tmp/x'
    env = processes.ros_environment(3, base={'ROS_DOMAIN_ID': '7'}, log_dir='/tmp/y')
    assert env['ROS_DOMAIN_ID'] == '3' and env['ROS_LOG_DIR'] == '/tmp/y'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_params_file_keeps_the_learner_state_next_to_it(tmp_path):
    data = {'controller': {'ros__parameters': {'task.dwell': 0.01}}, 'other': {}}
    path = processes.write_params_file(tmp_path / 'p.yaml', data, nodes=processes.NODE_NAMES,
                                       overrides={'controller': {'mode': 'lockstep'}})
    out = yaml.safe_load(path.read_text())
    assert list(out) == list(processes.NODE_NAMES)
    assert out['controller']['ros__parameters'] == {'task.dwell': 0.01, 'mode': 'lockstep'}
    assert out['ilc_learner']['ros__parameters']['state_dir'] == str(tmp_path / 'p_learner_state')
    with pytest.raises(ValueError):
        processes.write_params_file(tmp_path / 'bad.yaml', data, validate=True,
                                    overrides={'controller': {'task.dwell': -1.0}})


def test_process_group_merges_output_and_reports_an_exit(tmp_path):
    child = 'import sys; print("out"); print("err", file=sys.stderr)'
    with processes.ProcessGroup(log_dir=tmp_path) as group:
        proc = group.start([sys.executable, '-c', child], 'child', merge_output=True)
        proc.popen.wait(timeout=20.0)
        with pytest.raises(RuntimeError, match='child exited'):
            group.check_running()
    assert 'out' in proc.stdout and 'err' in proc.stdout
    assert (tmp_path / 'child.log').exists()


def test_launched_escalates_to_sigkill_and_keeps_logs():
    with ros_harness.launched([[sys.executable, '-c', STUBBORN_CHILD]], os.environ,
                              sigint_grace=0.5, sigterm_grace=0.5) as (child,):
        child.wait_for_output('ready', timeout=20.0)
        pid = child.pid
    assert child.returncode == -9
    assert _gone(pid)
    assert 'ready' in child.stdout


def test_launched_cleans_up_on_exception():
    with pytest.raises(RuntimeError, match='boom'):
        with ros_harness.launched([sys.executable, '-c', 'import time; time.sleep(60)'],
                                  os.environ) as (child,):
            pid = child.pid
            raise RuntimeError('boom')
    assert child.returncode is not None
    assert _gone(pid)


@pytest.mark.ros
def test_ping_pong_with_child_process():
    from std_msgs.msg import String

    with ros_harness.ros_context() as ros:
        assert ros.context.get_domain_id() == ros.domain_id
        with ros_harness.launched([[sys.executable, '-c', ECHO_CHILD]], ros.env,
                                  names=['echo']) as (child,):
            child.wait_for_output('ready', timeout=30.0)
            node = ros.create_node('harness_tester')
            replies = []
            node.create_subscription(String, 'pong', lambda m: replies.append(m.data), 10)
            pub = node.create_publisher(String, 'ping', 10)
            count = [0]

            def ping():
                count[0] += 1
                pub.publish(String(data=str(count[0])))

            ok = ros_harness.spin_until(ros, lambda: len(replies) >= 3, timeout=30.0,
                                        step=0.1, on_step=ping)
            assert ok, f'no pong from the child: {replies}\n{child.log}'
            assert all(r.startswith('pong:') for r in replies)
            pid = child.pid
    assert _gone(pid)
    assert child.returncode == 0, child.log
    assert 'clean exit' in child.stdout


@pytest.mark.ros
def test_other_domain_is_not_seen():
    from std_msgs.msg import String

    with ros_harness.ros_context() as ros:
        other = ros_harness.allocate_domain_id()
        try:
            with ros_harness.launched([[sys.executable, '-c', ECHO_CHILD]],
                                      ros_harness.ros_env(other)) as (child,):
                child.wait_for_output('ready', timeout=30.0)
                node = ros.create_node('harness_isolated')
                replies = []
                node.create_subscription(String, 'pong', replies.append, 10)
                pub = node.create_publisher(String, 'ping', 10)
                deadline = time.monotonic() + 2.0
                ros_harness.spin_until(
                    ros, lambda: time.monotonic() > deadline, timeout=5.0, step=0.1,
                    on_step=lambda: pub.publish(String(data='x')))
                assert replies == []
                assert node.count_subscribers('ping') == 0
        finally:
            ros_harness.release_domain_id(other)
