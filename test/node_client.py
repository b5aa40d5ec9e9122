"""
Test-side helpers for the node-set integration tests (``test_nodes_*.py``).

Configurations are written as temporary YAML files in the ``node: ros__parameters:``
form of ``config/`` (:func:`wirebonder_ff.processes.write_params_file`); the node set
is started from the colcon install tree, as ``ros2 run`` does, through
:func:`ros_harness.launched`; the test talks to it with one rclpy node
(:class:`NodeClient`): std_srvs/Trigger services, the rcl_interfaces parameter
services and topic subscriptions.
"""

import contextlib
import time

import numpy as np
from ros_harness import install_executable, launched, spin_until
from wirebonder_ff.processes import command, NODE_NAMES, write_params_file
import yaml

__all__ = ['NODES', 'SHORT_TASK', 'config_dict', 'write_config', 'node_command',
           'node_set', 'NodeClient', 'assert_records_agree']

NODES = NODE_NAMES
"""The three executables of the node set, in start order."""

SHORT_TASK = {'task.distances': [0.01], 'task.accelerations': [50.0], 'task.dwell': 0.01,
              'task.lead': 0.01, 'task.settle': 0.05}
"""One out-and-back move: about 330 samples at 2 kHz (well under a second in lockstep)."""


def config_dict(plant=None, controller=None, learner=None, task=SHORT_TASK):
    """
    Build a configuration mapping in the ``node: ros__parameters:`` form.

    Parameters
    ----------
    plant, controller, learner : dict, optional
        Parameters of plant_simulator, controller and ilc_learner (flat dotted names).
    task : dict
        ``task.*`` parameters of the controller (overridden by ``controller``).

    Returns
    -------
    dict
        ``{node: {'ros__parameters': {...}}}`` for the three nodes.

    """
    ctrl = dict(task)
    ctrl.update(controller or {})
    return {'plant_simulator': {'ros__parameters': dict(plant or {})},
            'controller': {'ros__parameters': ctrl},
            'ilc_learner': {'ros__parameters': dict(learner or {})}}


def write_config(path, data, node_key=None):
    """
    Write a configuration mapping as a ROS params file.

    The learner's ``state_dir`` (where it persists what it learned) is set to a
    folder next to ``path`` unless ``data`` sets it (or has no ``ilc_learner`` key):
    a test must neither read nor write ``~/.ros``, where other runs keep their state.

    Parameters
    ----------
    path : pathlib.Path
        File to write.
    data : dict
        ``{node: {'ros__parameters': {...}}}``.
    node_key : callable, optional
        Maps a node name to the key written in the file (e.g. a fully qualified
        name ``/axis_x/controller``); default the plain node name.

    Returns
    -------
    pathlib.Path
        ``path``.

    """
    return write_params_file(path, data, node_key=node_key)


def node_command(executable, params_file=None, ros_args=()):
    """
    Return the command line of one executable of the install tree.

    Parameters
    ----------
    executable : str
        ``plant_simulator``, ``controller``, ``ilc_learner`` or ``bringup``.
    params_file : pathlib.Path, optional
        Passed as ``--params-file``.
    ros_args : sequence of str
        Further ``--ros-args`` arguments (``-r __ns:=/x``, ``-p name:=value``).

    """
    install_executable(executable)  # skips the test without an install tree
    return command(executable, params_file, ros_args)


@contextlib.contextmanager
def node_set(ros, params_file, executables=NODES, ros_args=(), namespace=''):
    """
    Start executables of the node set and wait until their services answer.

    Parameters
    ----------
    ros : ros_harness.RosSession
        The test's session (its environment is given to the processes).
    params_file : pathlib.Path
        The params file of every process.
    executables : sequence of str
        Executables to start, e.g. :data:`NODES` or ``('bringup',)``.
    ros_args : sequence of str
        Further ``--ros-args`` arguments for every process.
    namespace : str
        The namespace the nodes run in (only used to find their services).

    Yields
    ------
    tuple
        ``(client, procs)``: a :class:`NodeClient` and the LaunchedProcess handles.

    """
    cmds = [node_command(exe, params_file, ros_args) for exe in executables]
    names = [f'{exe}{namespace.replace("/", "_")}' for exe in executables]
    with launched(cmds, ros.env, names=names) as procs:
        client = NodeClient(ros, namespace=namespace, procs=procs)
        nodes = NODES if 'bringup' in executables else executables
        client.wait_for_nodes(nodes)
        yield client, procs


class NodeClient:
    """
    One rclpy node of the test process that calls services and collects topics.

    Parameters
    ----------
    ros : ros_harness.RosSession
        The session; the node is created in it.
    namespace : str
        Namespace of the node set this client talks to ('' or e.g. ``/axis_x``).
    procs : list of ros_harness.LaunchedProcess, optional
        Processes whose output is added to assertion messages.

    """

    _count = 0

    def __init__(self, ros, namespace='', procs=()):
        NodeClient._count += 1
        self.ros = ros
        self.namespace = namespace.rstrip('/')
        self.procs = list(procs)
        self.node = ros.create_node(f'test_client_{NodeClient._count}')
        self._clients = {}

    # -- names and output ---------------------------------------------------------
    def name(self, relative):
        """Return the fully qualified name of ``relative`` in the client's namespace."""
        return f'{self.namespace}/{relative.lstrip("/")}'

    def logs(self):
        """Return the output of the processes so far (for assertion messages)."""
        return '\n'.join(p.log[-4000:] for p in self.procs)

    def spin_until(self, predicate, timeout=10.0):
        """Spin the session's nodes until ``predicate()`` holds; return whether it did."""
        return spin_until(self.ros, predicate, timeout=timeout, step=0.02)

    def spin_for(self, seconds):
        """Spin the session's nodes for ``seconds``."""
        end = time.monotonic() + seconds
        self.spin_until(lambda: time.monotonic() >= end, timeout=seconds + 5.0)

    # -- services -----------------------------------------------------------------
    def client(self, srv_type, service):
        """Return a (cached) client of ``service`` (relative to the namespace)."""
        key = (srv_type, self.name(service))
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, self.name(service))
        return self._clients[key]

    def wait_for_service(self, srv_type, service, timeout=30.0):
        """Wait until a service is available; fail the test with the logs if not."""
        cli = self.client(srv_type, service)
        assert self.spin_until(cli.service_is_ready, timeout), \
            f'{cli.srv_name} did not come up within {timeout} s\n{self.logs()}'
        return cli

    def wait_for_nodes(self, nodes, timeout=60.0):
        """Wait until the parameter services (and Trigger services) of ``nodes`` answer."""
        from rcl_interfaces.srv import GetParameters
        from std_srvs.srv import Trigger
        triggers = {'controller': 'start_trial', 'ilc_learner': 'run_ilc'}
        deadline = time.monotonic() + timeout
        for node in nodes:
            left = max(deadline - time.monotonic(), 1.0)
            self.wait_for_service(GetParameters, f'{node}/get_parameters', left)
            if node in triggers:
                self.wait_for_service(Trigger, f'{node}/{triggers[node]}', left)

    def call_async(self, srv_type, service, request, timeout=30.0):
        """Send a request (waiting for the service first); return the future."""
        cli = self.wait_for_service(srv_type, service, timeout)
        return cli.call_async(request)

    def result(self, future, timeout=60.0, what='service call'):
        """Spin until ``future`` is done; return its result or fail the test."""
        assert self.spin_until(future.done, timeout), \
            f'{what} did not answer within {timeout} s\n{self.logs()}'
        return future.result()

    def call(self, srv_type, service, request, timeout=60.0):
        """Call a service and return its response."""
        future = self.call_async(srv_type, service, request)
        return self.result(future, timeout, self.name(service))

    def trigger_async(self, service):
        """Call a std_srvs/Trigger service without waiting; return the future."""
        from std_srvs.srv import Trigger
        return self.call_async(Trigger, service, Trigger.Request())

    def trigger(self, service, timeout=60.0):
        """
        Call a std_srvs/Trigger service.

        Returns
        -------
        tuple
            ``(success, reply)``: the success flag and the message parsed as YAML.

        """
        from std_srvs.srv import Trigger
        response = self.call(Trigger, service, Trigger.Request(), timeout)
        return response.success, parse_reply(response.message)

    # -- parameters ---------------------------------------------------------------
    def set_parameters(self, node, values, atomically=False, timeout=20.0):
        """
        Set parameters through ``<node>/set_parameters`` (or ``_atomically``).

        Parameters
        ----------
        node : str
            Node name, relative to the namespace.
        values : dict or list
            ``{name: value}``, or a list of rcl_interfaces/Parameter messages (for
            explicit types, e.g. an empty double array).
        atomically : bool
            Use ``set_parameters_atomically`` (one result for the whole request).
        timeout : float
            Seconds to wait for the reply.

        Returns
        -------
        list of rcl_interfaces.msg.SetParametersResult
            One per parameter (one in all when ``atomically``).

        """
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically
        params = values if isinstance(values, list) else \
            [parameter_msg(k, v) for k, v in values.items()]
        if atomically:
            resp = self.call(SetParametersAtomically, f'{node}/set_parameters_atomically',
                             SetParametersAtomically.Request(parameters=params), timeout)
            return [resp.result]
        resp = self.call(SetParameters, f'{node}/set_parameters',
                         SetParameters.Request(parameters=params), timeout)
        return list(resp.results)

    def set_ok(self, node, values):
        """Set parameters and fail the test if any is refused."""
        results = self.set_parameters(node, values)
        bad = [(n, r.reason) for n, r in zip(values, results) if not r.successful]
        assert not bad, f'{node} refused {bad}'

    def get_parameters(self, node, names, timeout=20.0, resend=4.0):
        """
        Return ``{name: value}`` from ``<node>/get_parameters`` (ros2 param get).

        The request is sent again every ``resend`` seconds until one is answered
        (a read, safe to repeat): under discovery load rmw_fastrtps drops a
        response whose client reader the server has not matched within 100 ms
        ("failed to send response (timeout): client will not receive
        response"), so the node answered but the first reply never arrives.
        """
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        service = f'{node}/get_parameters'
        request = GetParameters.Request(names=list(names))
        cli = self.wait_for_service(GetParameters, service)
        futures = [cli.call_async(request)]
        deadline = time.monotonic() + timeout
        while not any(f.done() for f in futures):
            left = deadline - time.monotonic()
            if left <= 0.0:
                break
            if not self.spin_until(lambda: any(f.done() for f in futures), min(resend, left)):
                futures.append(cli.call_async(request))
        done = [f for f in futures if f.done()]
        assert done, (f'{self.name(service)} did not answer within {timeout} s '
                      f'({len(futures)} requests)\n{self.logs()}')
        resp = done[0].result()
        assert len(resp.values) == len(names), f'{node} returned {resp.values}'
        return {n: _plain(parameter_value_to_python(v)) for n, v in zip(names, resp.values)}

    # -- topics -------------------------------------------------------------------
    def collect(self, msg_type, topic, qos=10, convert=None):
        """
        Subscribe to ``topic`` (relative to the namespace, or absolute) and collect.

        Returns
        -------
        list
            Filled while the session spins with ``convert(msg)`` (or the messages).

        """
        out = []
        name = topic if topic.startswith('/') else self.name(topic)
        self.node.create_subscription(
            msg_type, name, lambda m: out.append(convert(m) if convert else m), qos)
        return out

    def collect_records(self, topic='trial/record'):
        """Collect decoded trial records (reliable, transient local, deep queue)."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64MultiArray
        from wirebonder_ff.nodes.messages import record_from_message
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        return self.collect(Float64MultiArray, topic, qos, record_from_message)

    def run_trial(self, records, timeout=60.0):
        """
        Call ``controller/start_trial`` and wait for the trial on ``records``.

        Returns
        -------
        wirebonder_ff.core.trials.TrialRecord
            The record of the trial the call started.

        """
        ok, reply = self.trigger('controller/start_trial')
        assert ok, f'start_trial refused: {reply}\n{self.logs()}'
        trial_id = reply['trial_id']

        def arrived():
            return any(r.meta.get('trial_id') == trial_id for r in records)

        assert self.spin_until(arrived, timeout), \
            f'trial {trial_id} did not arrive on trial/record\n{self.logs()}'
        return next(r for r in records if r.meta.get('trial_id') == trial_id)


def parse_reply(message):
    """Parse a Trigger reply message as YAML (a mapping), failing the test if it is not."""
    try:
        data = yaml.safe_load(message) if message else {}
    except yaml.YAMLError as err:
        raise AssertionError(f'reply is not YAML: {err}\n{message}') from None
    assert isinstance(data, dict), f'reply is not a YAML mapping: {message!r}'
    return data


def parameter_msg(name, value, type_=None):
    """
    Return an rcl_interfaces/Parameter message.

    Parameters
    ----------
    name : str
        Parameter name.
    value : object
        Python value (float, int, str, bool, list of float).
    type_ : rclpy.parameter.Parameter.Type, optional
        Explicit type, e.g. ``DOUBLE_ARRAY`` for an empty list; default the type
        :func:`wirebonder_ff.nodes.parameters.parameter_message` gives the value.

    """
    from rclpy.parameter import Parameter
    from wirebonder_ff.nodes.parameters import parameter_message
    if type_ is None:
        return parameter_message(name, value)
    return Parameter(name, type_, list(value) if isinstance(value, tuple) else value) \
        .to_parameter_msg()


def _plain(value):
    if hasattr(value, 'tolist'):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def assert_records_agree(got, expected, rtol=1e-9, what='trial'):
    """
    Assert that two trial records agree row by row to ``rtol`` of each row's scale.

    Parameters
    ----------
    got, expected : wirebonder_ff.core.trials.TrialRecord
        Records from the node set and from the offline core.
    rtol : float
        Allowed ``max|got - expected|`` relative to ``max|expected|`` per row.
    what : str
        Name of the trial in failure messages.

    """
    a, b = np.asarray(got.signals), np.asarray(expected.signals)
    assert a.shape == b.shape, f'{what}: shape {a.shape} != {b.shape}'
    for i, row in enumerate(('r', 'y', 'e', 'f', 'u')):
        scale = float(np.max(np.abs(b[i]))) or 1.0
        worst = float(np.max(np.abs(a[i] - b[i])))
        assert worst <= rtol * scale, \
            f'{what}: row {row} differs by {worst:.3g} (scale {scale:.3g})'
    for key in ('samples', 'clipped', 'saturated', 'aborted', 'rejected'):
        assert got.meta.get(key) == expected.meta.get(key), \
            f'{what}: meta {key} {got.meta.get(key)!r} != {expected.meta.get(key)!r}'
