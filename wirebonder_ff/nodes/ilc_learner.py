"""
ilc_learner: NOILC, the control-relevant Wiener fit and ILC-BF, driven by services.

Wraps :class:`wirebonder_ff.core.learning.FeedforwardLearner`. Trials run through
the controller: the learner sets the controller's ``feedforward.*`` parameters
through its parameter service, calls ``controller/start_trial`` and waits for
that trial on ``trial/record``. Services (std_srvs/Trigger, replies in YAML):

- ``~/run_ilc``: ``ilc.trials`` NOILC trials on the controller's current task;
  the per-trial rms error in the reply.
- ``~/fit_wiener``: the control-relevant fit on the last NOILC result; applies
  theta and phi to the controller (``feedforward.mode`` wiener).
- ``~/run_ilc_bf``: ILC-BF relearning of theta (``ilc_bf.mode``: wiener with phi
  fixed at the fit, or linear); applies the final theta.
- ``~/reset``: forget the learned signals and parameters (the state file too).

The learned state persists in ``state_dir`` (one file, written atomically after
every trial and every fit), so ``fit_wiener`` works after a ``kill -9`` and a
restart without new trials; a corrupt or foreign state file is reported, moved
aside, and the node starts clean.

Long calls run in their own executor thread (a reentrant callback group), so
the node keeps answering parameters, diagnostics and a concurrent call (which
is refused: one learning call at a time); progress goes to the log and to
``~/progress`` (std_msgs/String, YAML per trial).
"""

import math
import os
from pathlib import Path
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
import yaml

from .common import (check_overrides, declare_from_table, ParameterGuard, publish_status,
                     record_qos, run_node, yaml_reply)
from .controller import record_from_message
from ..core.config import gains_from
from ..core.learning import FeedforwardLearner, LearningError
from ..core.persistence import clear_state, load_state, move_aside, save_state, StateError
from ..core.plant import PlantParameters
from ..learned_params import controller_key, FILE_NAME, write_learned_params
from ..recording import recorded

__all__ = ['ControllerBackend', 'IlcLearnerNode', 'main']


class ControllerUnavailable(LearningError):
    """The controller did not answer in time."""


def _parameter_msg(name, value):
    pv = ParameterValue()
    if isinstance(value, str):
        pv.type, pv.string_value = ParameterType.PARAMETER_STRING, value
    elif isinstance(value, (list, tuple)):
        pv.type = ParameterType.PARAMETER_DOUBLE_ARRAY
        pv.double_array_value = [float(v) for v in value]
    else:
        pv.type, pv.double_value = ParameterType.PARAMETER_DOUBLE, float(value)
    return ParameterMsg(name=name, value=pv)


def _value_of(pv):
    kinds = {ParameterType.PARAMETER_DOUBLE: 'double_value',
             ParameterType.PARAMETER_INTEGER: 'integer_value',
             ParameterType.PARAMETER_STRING: 'string_value',
             ParameterType.PARAMETER_BOOL: 'bool_value',
             ParameterType.PARAMETER_DOUBLE_ARRAY: 'double_array_value'}
    if pv.type not in kinds:
        raise ValueError(f'unexpected parameter type {pv.type}')
    value = getattr(pv, kinds[pv.type])
    return list(value) if pv.type == ParameterType.PARAMETER_DOUBLE_ARRAY else value


def call_service(client, request, timeout):
    """
    Call a service from a thread other than the executor's; wait at most ``timeout``.

    Raises
    ------
    ControllerUnavailable
        No server within ``timeout`` seconds, or no answer within ``timeout``.

    """
    if not client.wait_for_service(timeout_sec=timeout):
        raise ControllerUnavailable(f'{client.srv_name} is not available '
                                    f'(waited {timeout:g} s)')
    future = client.call_async(request)
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    if not done.wait(timeout):
        client.remove_pending_request(future)
        raise ControllerUnavailable(f'{client.srv_name} did not answer within '
                                    f'{timeout:g} s')
    return future.result()


class ControllerBackend:
    """
    Trial backend (see :mod:`wirebonder_ff.core.learning`) through the controller.

    Parameters
    ----------
    node : rclpy.node.Node
        The learner node (its executor must spin other threads while a call waits).
    controller : str
        Name of the controller node, relative to the learner's namespace.
    timeout : callable
        Returns the time allowed for one trial [s].

    """

    def __init__(self, node, controller, timeout):
        self.node = node
        self.timeout = timeout
        self.controller = controller
        self._group = ReentrantCallbackGroup()
        self._clients = {}
        self._records = {}
        self._cond = threading.Condition()
        self.bad_records = 0
        node.create_subscription(Float64MultiArray, 'trial/record', self._on_record,
                                 record_qos(), callback_group=MutuallyExclusiveCallbackGroup())
        self.sample_time = None
        self.gains = None
        self.settle_samples = 0
        self.task_id = None

    def _on_record(self, msg):
        try:
            record = record_from_message(msg)
        except ValueError as err:
            self.bad_records += 1
            self.node.get_logger().error(f'trial record refused: {err}')
            return
        with self._cond:
            self._records[record.meta.get('trial_id')] = (time.monotonic(), record)
            while len(self._records) > 8:
                self._records.pop(next(iter(self._records)))
            self._cond.notify_all()

    _SERVICES = {'get_parameters': GetParameters,
                 'set_parameters_atomically': SetParametersAtomically,
                 'start_trial': Trigger}

    def _client(self, service):
        client = self._clients.get(service)
        if client is None:
            client = self.node.create_client(self._SERVICES[service],
                                             f'{self.controller}/{service}',
                                             callback_group=self._group)
            self._clients[service] = client
        return client

    def _forget_clients(self):
        # A controller killed by SIGKILL stays matched (and may get the requests)
        # until its DDS lease runs out; new clients match the running one only.
        for client in self._clients.values():
            self.node.destroy_client(client)
        self._clients = {}

    def _call(self, service, request, timeout=5.0):
        for attempt in (1, 2):
            client = self._client(service)
            try:
                return call_service(client, request, timeout)
            except ControllerUnavailable:
                if not client.service_is_ready():
                    raise  # no server at all
            self._forget_clients()
            if attempt == 1:
                self.node.get_logger().warning(
                    f'{client.srv_name} did not answer within {timeout:g} s: asking again '
                    'with new clients (was the controller restarted?)')
        raise ControllerUnavailable(f'{client.srv_name} did not answer within {timeout:g} s '
                                    '(twice, the second time with new clients)')

    def refresh(self):
        """Read the controller's servo rate, gains and task settle time."""
        names = ['servo_rate_hz', 'feedback.kp', 'feedback.ki', 'feedback.kd',
                 'feedback.tau', 'task.settle']
        resp = self._call('get_parameters', GetParameters.Request(names=names))
        if len(resp.values) != len(names):
            raise ControllerUnavailable('the controller did not return its parameters')
        values = {n: _value_of(v) for n, v in zip(names, resp.values)}
        self.sample_time = 1.0 / values['servo_rate_hz']
        self.gains = gains_from(values)
        self.settle_samples = int(round(values['task.settle'] / self.sample_time))

    def set_parameters(self, values):
        """Set controller parameters atomically; raise LearningError if refused."""
        req = SetParametersAtomically.Request(
            parameters=[_parameter_msg(k, v) for k, v in values.items()])
        result = self._call('set_parameters_atomically', req).result
        if not result.successful:
            raise LearningError(f'the controller refused {sorted(values)}: {result.reason}')

    def run(self, spec):
        """Run one trial with feedforward ``spec``; return its TrialRecord."""
        values = {'feedforward.mode': spec.mode, 'feedforward.theta': list(spec.theta),
                  'feedforward.phi': spec.phi}
        if spec.mode == 'ilc':
            values['feedforward.signal'] = list(spec.signal)
        self.set_parameters(values)
        asked = time.monotonic()
        resp = self._call('start_trial', Trigger.Request())
        info = yaml.safe_load(resp.message) if resp.message else {}
        if not resp.success:
            raise LearningError(f'the controller refused the trial: {info.get("error", info)}')
        trial_id = info['trial_id']
        deadline = time.monotonic() + self.timeout() + float(info.get('duration_s', 0.0))
        with self._cond:
            while trial_id not in self._records or self._records[trial_id][0] < asked:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise ControllerUnavailable(
                        f'trial {trial_id} did not come back within the trial timeout; '
                        'are the controller and the plant running?')
                self._cond.wait(timeout=min(left, 0.5))
            record = self._records.pop(trial_id)[1]
        self.task_id = record.meta.get('task_id')
        return record


class IlcLearnerNode(Node):
    """The ILC learner node (see the module docstring)."""

    def __init__(self, name='ilc_learner', **kwargs):
        super().__init__(name, **kwargs)
        self.values = declare_from_table(self, 'ilc_learner')
        check_overrides(self, 'ilc_learner')
        ParameterGuard(self, 'ilc_learner', self.values, applied=self._on_applied)
        v = self.values
        self.learner = FeedforwardLearner(self._nominal(), v['ilc.wf_relative'], v['ilc.we'],
                                          v['fit.grid_points'], v['ilc_bf.w_relative'],
                                          v['ilc.max_bad_fraction'], v['ilc.divergence_factor'])
        self.backend = ControllerBackend(self, self.values['controller_name'],
                                         lambda: self.values['trial_timeout'])
        self._busy = threading.Lock()
        self.state = 'idle'
        self.last_error = ''
        self.state_file = self._state_path()
        self._load_state()
        self.progress_pub = self.create_publisher(String, '~/progress', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        group = ReentrantCallbackGroup()
        for service, handler in (('run_ilc', self._run_ilc), ('fit_wiener', self._fit_wiener),
                                 ('run_ilc_bf', self._run_ilc_bf), ('reset', self._reset)):
            self.create_service(Trigger, f'~/{service}', self._guarded(service, handler),
                                callback_group=group)
        self.create_timer(1.0, self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info('ilc_learner ready')

    def _state_path(self):
        folder = self.values['state_dir']
        if not folder:
            ns = self.get_namespace().strip('/')
            folder = os.path.join(os.path.expanduser('~'), '.ros', 'wirebonder_ff', ns,
                                  self.get_name())
        return Path(folder) / 'learner_state.npz'

    def _load_state(self):
        try:
            loaded = load_state(self.state_file)
            if loaded is not None:
                try:
                    self.learner.restore(*loaded)
                except (AttributeError, KeyError, TypeError, ValueError) as err:
                    raise StateError(f'{self.state_file}: inconsistent content: {err}') from None
                self.get_logger().info(
                    f'learned state loaded from {self.state_file}: '
                    f'{len(self.learner.noilc_rms)} NOILC trials, '
                    f'fit {"yes" if self.learner.wiener else "no"}')
        except Exception as err:  # noqa: B902 - any unreadable state: set aside, start clean
            target = move_aside(self.state_file)
            self.learner.reset()
            self.last_error = f'state file refused and moved to {target}: {err}'
            self.get_logger().error(self.last_error + '; starting clean')

    def _save_state(self):
        try:
            save_state(self.state_file, *self.learner.state())
        except OSError as err:
            self.last_error = f'cannot save the learned state to {self.state_file}: {err}'
            self.get_logger().error(self.last_error)

    def _nominal(self):
        v = self.values
        return PlantParameters(mass=v['model.mass'], motor_constant=v['model.motor_constant'],
                               damping=v['model.damping'], i_max=math.inf, noise_std=0.0,
                               encoder_resolution=0.0)

    def _on_applied(self, changed):
        v = self.values
        lr = self.learner
        lr.nominal_model = self._nominal()
        lr.wf_relative, lr.we = v['ilc.wf_relative'], v['ilc.we']
        lr.grid_points, lr.ilc_bf_w_relative = v['fit.grid_points'], v['ilc_bf.w_relative']
        lr.max_bad_fraction = v['ilc.max_bad_fraction']
        lr.divergence_factor = v['ilc.divergence_factor']
        lr._models = {}

    def _guarded(self, service, handler):
        def call(request, response):
            if not self._busy.acquire(blocking=False):
                return yaml_reply(response, False, error=f'busy: {self.state} is running; '
                                  'one learning call at a time')
            self.state = service
            started = time.monotonic()
            try:
                fields = handler()
                fields['seconds'] = round(time.monotonic() - started, 3)
                self.last_error = ''
                return yaml_reply(response, True, **fields)
            except Exception as err:  # noqa: B902 - a call must answer, whatever failed
                known = isinstance(err, (LearningError, ValueError))
                text = str(err) if known else f'{type(err).__name__}: {err}'
                self.last_error = text
                self.get_logger().error(f'{service} failed: {text}')
                for event in self.learner.events:
                    self.get_logger().warning(event)
                extra = {}
                if service == 'run_ilc':
                    extra = {'rms_error': [float(f'{v:.9g}') for v in self.learner.noilc_rms],
                             'events': list(self.learner.events)}
                return yaml_reply(response, False, error=text, **extra)
            finally:
                self.state = 'idle'
                self._busy.release()
        return call

    def _progress(self, what, **fields):
        msg = String()
        msg.data = yaml.safe_dump({'call': what, **fields}, sort_keys=False,
                                  default_flow_style=True).strip()
        self.progress_pub.publish(msg)

    def _run_ilc(self):
        self.backend.refresh()
        trials = self.values['ilc.trials']

        def progress(j, rec):
            self.get_logger().info(f'NOILC trial {j + 1}/{trials}: rms error '
                                   f'{rec.rms_error:.4g} m')
            self._progress('run_ilc', trial=j + 1, of=trials, rms_error=rec.rms_error)
            self._save_state()

        try:
            with self._recorded('run_ilc') as backend:
                rms = self.learner.run_ilc(backend, trials, progress=progress)
        finally:
            self._save_state()
        for event in self.learner.events:
            self.get_logger().warning(event)
        peak = self.learner.feedforward
        return {'trials': trials, 'task_id': self.learner.task_id,
                'rms_error': [float(f'{v:.9g}') for v in rms], 'events': self.learner.events,
                'peak_feedforward': None if peak is None else float(abs(peak).max())}

    def _fit_wiener(self):
        if self.learner.feedforward is None:
            raise LearningError('no NOILC data yet: call run_ilc first')
        self.backend.refresh()
        fit = self.learner.fit(self.backend.sample_time, self.backend.gains)
        self._save_state()
        self._write_learned_params('wiener', fit.theta, fit.phi)
        self.backend.set_parameters({'feedforward.mode': 'wiener',
                                     'feedforward.theta': [float(v) for v in fit.theta],
                                     'feedforward.phi': float(fit.phi)})
        lin = self.learner.linear
        return {'applied': True, 'wiener': {**fit.as_dict(), 'grid': fit.grid},
                'linear': lin.as_dict(),
                'phi_over_peak_noilc': fit.phi / float(abs(self.learner.feedforward).max())}

    def _run_ilc_bf(self):
        self.backend.refresh()
        mode, trials = self.values['ilc_bf.mode'], self.values['ilc_bf.trials']

        def progress(j, theta, rec):
            self.get_logger().info(f'ILC-BF ({mode}) trial {j + 1}/{trials}: theta '
                                   f'{[round(float(t), 8) for t in theta]}, rms error '
                                   f'{rec.rms_error:.4g} m')
            self._progress('run_ilc_bf', trial=j + 1, of=trials, rms_error=rec.rms_error,
                           theta=[float(t) for t in theta])

        with self._recorded('run_ilc_bf') as backend:
            result = self.learner.run_ilc_bf(backend, trials, mode, progress=progress)
        self._save_state()
        self._write_learned_params(mode, result.theta, result.phi)
        ff = {'feedforward.mode': 'wiener' if mode == 'wiener' else 'linear',
              'feedforward.theta': [float(v) for v in result.theta]}
        if mode == 'wiener':
            ff['feedforward.phi'] = float(result.phi)
        self.backend.set_parameters(ff)
        return {'mode': mode, 'task_id': self.backend.task_id,
                'theta': [float(v) for v in result.theta],
                'phi': float(result.phi) if math.isfinite(result.phi) else None,
                'thetas': result.thetas, 'rms_error': [float(f'{v:.9g}')
                                                       for v in result.rms_error]}

    def _recorded(self, call):
        """Record the trials of one call as a new bag when recording.directory is set."""
        return recorded(self.backend, self.values['recording.directory'],
                        f'{self.get_name()}_{call}', self.values['recording.servo_streams'],
                        self.get_namespace())

    def _write_learned_params(self, mode, theta, phi):
        """Write learned_params.yaml (params-file form) next to the state file."""
        path = self.state_file.parent / FILE_NAME
        key = controller_key(self.get_namespace(), self.values['controller_name'])
        try:
            write_learned_params(path, mode if math.isfinite(phi) else 'linear', theta, phi,
                                 key)
            self.get_logger().info(f'learned parameters written to {path} ({key})')
        except (OSError, ValueError) as err:
            self.last_error = f'cannot write {path}: {err}'
            self.get_logger().error(self.last_error)

    def _reset(self):
        self.learner.reset()
        clear_state(self.state_file)
        return {'reset': True, 'state_file': str(self.state_file)}

    def _publish_diagnostics(self):
        lr = self.learner
        level = DiagnosticStatus.WARN if self.last_error else DiagnosticStatus.OK
        values = {'state': self.state, 'noilc_trials': len(lr.noilc_rms),
                  'last_rms_error': lr.noilc_rms[-1] if lr.noilc_rms else '',
                  'fitted': lr.wiener is not None,
                  'phi': lr.wiener.phi if lr.wiener is not None else '',
                  'bad_records': self.backend.bad_records, 'last_error': self.last_error}
        publish_status(self, self.diag_pub, 'learning', level, self.last_error or self.state,
                       values)


def main(args=None):
    """Run the ILC learner node."""
    return run_node(IlcLearnerNode, args, background=True)


if __name__ == '__main__':
    raise SystemExit(main())
