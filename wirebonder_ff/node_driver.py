"""
Drive the ROS 2 node set for ``reproduce`` (the paper's experiment through the nodes).

:class:`NodeSetDriver` implements the driver protocol of
:mod:`wirebonder_ff.reproduce` only through the node set's services, topics and
parameters: ``/ilc_learner/run_ilc``, ``fit_wiener``, ``run_ilc_bf``, ``identify``,
``/controller/start_trial``, the controller's and learner's parameter services,
and ``trial/record``. It starts the three executables (from the colcon install
tree when it exists, else ``python -m wirebonder_ff.nodes.<name>``) with the
configuration as ``--params-file``, in a :class:`wirebonder_ff.processes.ProcessGroup`
(ended by process group on :meth:`NodeSetDriver.close`), or attaches to a running
node set.
"""

import os
from pathlib import Path
import tempfile
import threading
import time

from rcl_interfaces.srv import SetParametersAtomically
import rclpy
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml

from .nodes.controller_client import call_service, ControllerBackend
from .nodes.messages import record_from_message, record_qos
from .nodes.parameters import parameter_message
from .processes import (command, CONTROLLER, ILC_LEARNER, NODE_NAMES, ProcessGroup,
                        ros_environment)

__all__ = ['NodeSetDriver']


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
        self.progress = progress
        self.processes = None
        self.log_dir = None
        if not attach:
            self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix='wirebonder_ff_nodes_'))
            self.log_dir.mkdir(parents=True, exist_ok=True)
        # rcl's log files of this process and of the nodes it starts go with the node logs
        # (unless the caller chose a ROS_LOG_DIR)
        keep = self.log_dir is None or os.environ.get('ROS_LOG_DIR')
        env = ros_environment(log_dir=None if keep else self.log_dir / 'ros_log')
        os.environ.update(env)
        if not attach:
            self._start(config_path, env)
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node('reproduce_driver', context=self._context)
        self._executor = MultiThreadedExecutor(num_threads=3, context=self._context)
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._executor.spin, daemon=True)
        self._spinner.start()
        self._records = []
        self.backend = ControllerBackend(self.node, CONTROLLER, lambda: 120.0)
        self._collect = False
        self.node.create_subscription(Float64MultiArray, 'trial/record', self._on_record,
                                      record_qos())
        self._learner = {name: self.node.create_client(Trigger, f'{ILC_LEARNER}/{name}')
                         for name in ('run_ilc', 'fit_wiener', 'run_ilc_bf', 'reset',
                                      'identify')}
        self._learner_params = self.node.create_client(
            SetParametersAtomically, f'{ILC_LEARNER}/set_parameters_atomically')
        deadline = time.monotonic() + startup_timeout
        for client in list(self._learner.values()) + [self._learner_params]:
            if not client.wait_for_service(timeout_sec=max(deadline - time.monotonic(), 0.1)):
                self.close()
                raise RuntimeError(f'the node set did not come up: {client.srv_name} is '
                                   f'missing after {startup_timeout:g} s{self._log_hint()}')
        self.backend.refresh()
        self._call('reset')

    def _start(self, config_path, env):
        self.processes = ProcessGroup(env, self.log_dir)
        for name in NODE_NAMES:
            ros_args = []
            if name == ILC_LEARNER:  # keep this run's learned state with its logs
                ros_args = ['-p', f'state_dir:={self.log_dir / "learner_state"}']
            self.processes.start(command(name, config_path, ros_args, fallback=True), name,
                                 merge_output=True)
        self.progress(f'started {", ".join(NODE_NAMES)} (ROS_DOMAIN_ID '
                      f'{env["ROS_DOMAIN_ID"]}, logs in {self.log_dir})')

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
            raise RuntimeError(f'{ILC_LEARNER}/{service} failed: {info.get("error", info)}')
        return info

    def _set_learner(self, values):
        params = [parameter_message(name, value) for name, value in values.items()]
        req = SetParametersAtomically.Request(parameters=params)
        result = call_service(self._learner_params, req, 5.0).result
        if not result.successful:
            raise RuntimeError(f'{ILC_LEARNER} refused {sorted(values)}: {result.reason}')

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
                'feedforward': last.f.copy(), 'reference': last.r.copy(),
                'saturation_slope': info.get('saturation_slope'),
                'friction': info.get('friction')}

    def fit(self):
        """Fit through ``/ilc_learner/fit_wiener``."""
        info = self._call('fit_wiener')
        return {'wiener': info['wiener'], 'linear': info['linear'],
                'models': {k: info[k] for k in ('models', 'best_model', 'model_choice')}}

    def ilc_bf(self, mode, trials, model=None):
        """Run ILC-BF through ``/ilc_learner/run_ilc_bf`` (``ilc_bf.model`` for a model)."""
        values = {'ilc_bf.mode': mode, 'ilc_bf.trials': int(trials)}
        if mode == 'model':
            values['ilc_bf.model'] = model or ''
        self._set_learner(values)
        info = self._call('run_ilc_bf')
        return {'theta': info['theta'], 'thetas': info['thetas'],
                'rms_error': info['rms_error']}

    def identify(self):
        """
        Identify the nominal model through ``/ilc_learner/identify``.

        Returns
        -------
        dict
            The ``identification`` entry of the reply (``mass_over_kf``,
            ``damping_over_kf``, ``flex_modes``, ``fit_error``, ``seconds``).

        Raises
        ------
        RuntimeError
            If the learner refused (the reason in the message).

        """
        return self._call('identify')['identification']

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
        if self.processes is not None:
            self.processes.stop()
