"""
Drive the ROS 2 node set for ``reproduce`` (the paper's experiment through the nodes).

:class:`NodeSetDriver` implements the driver protocol of
:mod:`wirebonder_ff.reproduce` only through the node set's services, topics and
parameters: ``/ilc_learner/run_ilc``, ``fit_wiener``, ``run_ilc_bf``,
``/controller/start_trial``, the controller's and learner's parameter services,
and ``trial/record``. It starts the three executables (from the colcon install
tree when it exists, else ``python -m wirebonder_ff.nodes.<name>``) with the
configuration as ``--params-file``, or attaches to a running node set.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time

from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParametersAtomically
import rclpy
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml

from .nodes.controller_client import call_service, ControllerBackend
from .nodes.messages import record_from_message, record_qos
from .nodes.parameters import parameter_message as _parameter_msg
from .ros_domains import allocate_domain_id

__all__ = ['NodeSetDriver']

NODES = ('plant_simulator', 'controller', 'ilc_learner')


def _executable(name):
    root = Path(__file__).resolve().parents[1]
    exe = root / 'install' / 'wirebonder_ff' / 'lib' / 'wirebonder_ff' / name
    if exe.exists():
        return [str(exe)]
    return [sys.executable, '-m', f'wirebonder_ff.nodes.{name}']


def ros_environment(environ=None):
    """
    Return an environment that keeps DDS on loopback and on a domain of its own.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is forced to LOCALHOST; a ``ROS_DOMAIN_ID``
    already set is kept, else one is reserved for this process
    (:mod:`wirebonder_ff.ros_domains`).
    """
    env = dict(os.environ if environ is None else environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if 'ROS_DOMAIN_ID' not in env:
        env['ROS_DOMAIN_ID'] = str(allocate_domain_id())
    prefix = sys.prefix
    paths = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if prefix not in paths:
        paths.append(prefix)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(paths)
    env['PYTHONUNBUFFERED'] = '1'
    return env


class NodeSetDriver:
    """
    The reproduce driver protocol over the ROS 2 node set.

    Parameters
    ----------
    config_path : str
        Parameters file for the nodes.
    progress : callable
        ``progress(text)`` for progress lines.
    attach : bool
        Use a node set that is already running instead of starting one.
    log_dir : str, optional
        Where the started nodes' output goes (default: a temporary folder).
    startup_timeout : float
        Time allowed for the nodes to come up [s].

    """

    def __init__(self, config_path, progress=print, attach=False, log_dir=None,
                 startup_timeout=30.0):
        os.environ.update(ros_environment())
        self.progress = progress
        self.processes = []
        self._logs = []
        if not attach:
            self._start(config_path, log_dir)
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node('reproduce_driver', context=self._context)
        self._executor = MultiThreadedExecutor(num_threads=3, context=self._context)
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._executor.spin, daemon=True)
        self._spinner.start()
        self._records = []
        self.backend = ControllerBackend(self.node, 'controller', lambda: 120.0)
        self._collect = False
        self.node.create_subscription(Float64MultiArray, 'trial/record', self._on_record,
                                      record_qos())
        self._learner = {name: self.node.create_client(Trigger, f'ilc_learner/{name}')
                         for name in ('run_ilc', 'fit_wiener', 'run_ilc_bf', 'reset')}
        self._learner_params = self.node.create_client(
            SetParametersAtomically, 'ilc_learner/set_parameters_atomically')
        deadline = time.monotonic() + startup_timeout
        for client in list(self._learner.values()) + [self._learner_params]:
            if not client.wait_for_service(timeout_sec=max(deadline - time.monotonic(), 0.1)):
                self.close()
                raise RuntimeError(f'the node set did not come up: {client.srv_name} is '
                                   f'missing after {startup_timeout:g} s{self._log_hint()}')
        self.backend.refresh()
        self._call('reset')

    def _start(self, config_path, log_dir):
        log_dir = Path(log_dir or tempfile.mkdtemp(prefix='wirebonder_ff_nodes_'))
        log_dir.mkdir(parents=True, exist_ok=True)
        env = ros_environment()
        env.setdefault('ROS_LOG_DIR', str(log_dir / 'ros_log'))  # rcl's log files, kept here
        for name in NODES:
            log = open(log_dir / f'{name}.log', 'w', encoding='utf-8')
            self._logs.append(log)
            cmd = _executable(name) + ['--ros-args', '--params-file', str(config_path)]
            if name == 'ilc_learner':  # keep this run's learned state with its logs
                cmd += ['-p', f'state_dir:={log_dir / "learner_state"}']
            self.processes.append(subprocess.Popen(cmd, env=env, stdout=log,
                                                   stderr=subprocess.STDOUT,
                                                   start_new_session=True))
        self.log_dir = log_dir
        self.progress(f'started {", ".join(NODES)} (ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}, '
                      f'logs in {log_dir})')

    def _log_hint(self):
        return f' (node logs in {self.log_dir})' if self.processes else ''

    def _on_record(self, msg):
        if self._collect:
            try:
                self._records.append(record_from_message(msg))
            except ValueError:
                pass

    def _call(self, service, timeout=3600.0):
        resp = call_service(self._learner[service], Trigger.Request(), timeout)
        info = yaml.safe_load(resp.message) if resp.message else {}
        if not resp.success:
            raise RuntimeError(f'ilc_learner/{service} failed: {info.get("error", info)}')
        return info

    def _set_learner(self, values):
        params = []
        for name, value in values.items():
            if isinstance(value, int) and not isinstance(value, bool):
                params.append(Parameter(name=name, value=ParameterValue(
                    type=ParameterType.PARAMETER_INTEGER, integer_value=value)))
            else:
                params.append(_parameter_msg(name, value))
        req = SetParametersAtomically.Request(parameters=params)
        result = call_service(self._learner_params, req, 5.0).result
        if not result.successful:
            raise RuntimeError(f'ilc_learner refused {sorted(values)}: {result.reason}')

    # -- the driver protocol ----------------------------------------------------------
    def set_task(self, task):
        """Set the controller's task (its feedforward goes to none with it)."""
        self.backend.set_parameters({
            'feedforward.mode': 'none', 'task.distances': list(task.distances),
            'task.accelerations': list(task.accelerations), 'task.dwell': task.dwell,
            'task.lead': task.lead, 'task.settle': task.settle})

    def noilc(self, trials):
        """Run NOILC through ``/ilc_learner/run_ilc``."""
        self._set_learner({'ilc.trials': int(trials)})
        self._records, self._collect = [], True
        try:
            info = self._call('run_ilc')
        finally:
            self._collect = False
        time.sleep(0.2)
        records = [r for r in self._records if r.meta.get('feedforward') in ('none', 'ilc')]
        last = records[-1]
        return {'rms_error': info['rms_error'], 'records': records,
                'feedforward': last.f.copy(), 'reference': last.r.copy()}

    def fit(self):
        """Fit through ``/ilc_learner/fit_wiener``."""
        info = self._call('fit_wiener')
        return {'wiener': info['wiener'], 'linear': info['linear']}

    def ilc_bf(self, mode, trials):
        """Run ILC-BF through ``/ilc_learner/run_ilc_bf``."""
        self._set_learner({'ilc_bf.mode': mode, 'ilc_bf.trials': int(trials)})
        info = self._call('run_ilc_bf')
        return {'theta': info['theta'], 'thetas': info['thetas'],
                'rms_error': info['rms_error']}

    def trial(self, spec):
        """Run one trial through the controller's parameters and ``start_trial``."""
        return self.backend.run(spec)

    def close(self):
        """Shut down the client and end the started nodes, by pid."""
        try:
            self._executor.shutdown()
            self.node.destroy_node()
            self._context.try_shutdown()
        except Exception:  # noqa: B902 - best effort on the way out
            pass
        for proc in self.processes:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        for proc in self.processes:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
        for log in self._logs:
            log.close()
        self.processes = []
