"""
The controller as a trial backend, through its services and topics.

:class:`ControllerBackend` is the trial backend (see
:mod:`wirebonder_ff.core.learning`) of the ``ilc_learner`` node and of the node
driver: it sets the controller's ``feedforward.*`` parameters through its
parameter service, calls ``controller/start_trial`` and waits for that trial on
``trial/record``. :meth:`ControllerBackend.run_excitation` runs an excitation
trial (``task.kind`` reference) and restores the task and feedforward after it.
:func:`call_service` calls a service from a thread other than
the executor's with a timeout.
"""

import threading
import time

import numpy as np
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml

from .messages import record_from_message, record_qos
from .parameters import parameter_message, parameter_value
from ..core.config import gains_from, task_from
from ..core.learning import LearningError
from ..core.model_specs import controller_parameters
from ..core.parameter_table import node_defaults

__all__ = ['call_service', 'ControllerUnavailable', 'ControllerBackend']


class ControllerUnavailable(LearningError):
    """The controller did not answer in time."""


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
        self.delay_samples = 0
        self.task_id = None
        self.u_max = None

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

    def get_parameters(self, names):
        """Return ``{name: value}`` of controller parameters."""
        names = list(names)
        resp = self._call('get_parameters', GetParameters.Request(names=names))
        if len(resp.values) != len(names):
            raise ControllerUnavailable('the controller did not return its parameters')
        try:
            return {n: parameter_value(v) for n, v in zip(names, resp.values)}
        except ValueError as err:
            raise ControllerUnavailable(f'the controller lacks one of {names}: {err}') from None

    def refresh(self):
        """Read the controller's servo rate, gains, actuator limit, loop delay, settle time."""
        values = self.get_parameters(['servo_rate_hz', 'feedback.kp', 'feedback.ki',
                                      'feedback.kd', 'feedback.tau', 'task.settle', 'u_max',
                                      'servo.delay_samples'])
        self.u_max = values['u_max']
        self.sample_time = 1.0 / values['servo_rate_hz']
        self.gains = gains_from(values)
        self.settle_samples = int(round(values['task.settle'] / self.sample_time))
        self.delay_samples = int(values['servo.delay_samples'])  # the learner's SP_hat z^-d

    def current_task_id(self):
        """Return the id of the controller's current task (its ``task.*`` parameters)."""
        names = [n for n in node_defaults('controller') if n.startswith('task.')]
        resp = self._call('get_parameters', GetParameters.Request(names=names))
        if len(resp.values) != len(names):
            raise ControllerUnavailable('the controller did not return its task')
        return task_from({n: parameter_value(v) for n, v in zip(names, resp.values)}).task_id

    def set_parameters(self, values):
        """Set controller parameters atomically; raise LearningError if refused."""
        req = SetParametersAtomically.Request(
            parameters=[parameter_message(k, v) for k, v in values.items()])
        result = self._call('set_parameters_atomically', req).result
        if not result.successful:
            raise LearningError(f'the controller refused {sorted(values)}: {result.reason}')

    def run(self, spec):
        """Run one trial with feedforward ``spec``; return its TrialRecord."""
        values = controller_parameters(spec)  # every feedforward.* of the spec, at once
        if spec.mode == 'ilc':
            values['feedforward.signal'] = list(spec.signal)
        self.set_parameters(values)
        record = self._start_and_wait()
        self.task_id = record.meta.get('task_id')
        return record

    _EXCITATION = ('task.kind', 'task.reference', 'feedforward.mode', 'feedforward.signal')

    def run_excitation(self, reference, feedforward):
        """
        Run one excitation trial: a given reference and feedforward, not the task's.

        Sets ``task.kind`` reference, ``task.reference``, ``feedforward.mode`` ilc
        and ``feedforward.signal`` in one atomic request, runs the trial, and sets
        the four back to what they were (also when the trial failed), as
        :meth:`wirebonder_ff.core.simulated_backend.SimulationBackend.run_excitation`
        leaves the task unchanged.

        Parameters
        ----------
        reference, feedforward : numpy.ndarray
            r [m] and f [A], shape ``(N,)``, N >= 2, finite.

        Returns
        -------
        wirebonder_ff.core.trials.TrialRecord
            The trial; ``meta['excitation']`` is True, ``meta['task_id']`` the
            reference's own (``ref-...``).

        Raises
        ------
        ValueError
            If r or f is not finite, not 1-D or of different lengths.
        LearningError
            If the controller refuses the trial or the restore.

        """
        r = np.asarray(reference, dtype=float)
        f = np.asarray(feedforward, dtype=float)
        if r.ndim != 1 or r.shape != f.shape or r.size < 2:
            raise ValueError(f'reference {r.shape} and feedforward {f.shape} must be 1-D, of '
                             'equal length >= 2')
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(f))):
            raise ValueError('reference and feedforward must be finite')
        previous = self.get_parameters(self._EXCITATION)
        self.set_parameters({'task.kind': 'reference', 'task.reference': r,
                             'feedforward.mode': 'ilc', 'feedforward.signal': f})
        record = None
        try:
            record = self._start_and_wait()
        finally:
            self._restore(previous, failed=record is None)
        if not record.meta.get('excitation'):
            raise LearningError(f'trial {record.meta.get("trial_id")} is not an excitation '
                                'trial (does the controller know task.kind?)')
        return record

    def _restore(self, previous, failed=False):
        try:
            self.set_parameters(previous)
        except LearningError as err:
            self.node.get_logger().error(f'the task after the excitation trial was not '
                                         f'restored: {err}')
            if not failed:
                raise

    def _start_and_wait(self):
        """Call ``start_trial`` and wait for the trial's record."""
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
            return self._records.pop(trial_id)[1]
