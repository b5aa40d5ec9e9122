"""
The controller as a trial backend, through its services and topics.

:class:`ControllerBackend` is the trial backend (see
:mod:`wirebonder_ff.core.learning`) of the ``ilc_learner`` node and of the node
driver: it sets the controller's ``feedforward.*`` parameters through its
parameter service, calls ``controller/start_trial`` and waits for that trial on
``trial/record``. :func:`call_service` calls a service from a thread other than
the executor's with a timeout.
"""

import threading
import time

from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml

from .messages import record_from_message, record_qos
from .parameters import parameter_message, parameter_value
from ..core.config import gains_from
from ..core.learning import LearningError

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
        """Read the controller's servo rate, gains, loop delay and task settle time."""
        names = ['servo_rate_hz', 'feedback.kp', 'feedback.ki', 'feedback.kd',
                 'feedback.tau', 'task.settle', 'servo.delay_samples']
        resp = self._call('get_parameters', GetParameters.Request(names=names))
        if len(resp.values) != len(names):
            raise ControllerUnavailable('the controller did not return its parameters')
        values = {n: parameter_value(v) for n, v in zip(names, resp.values)}
        self.sample_time = 1.0 / values['servo_rate_hz']
        self.gains = gains_from(values)
        self.settle_samples = int(round(values['task.settle'] / self.sample_time))
        self.delay_samples = int(values['servo.delay_samples'])  # the learner's SP_hat z^-d

    def set_parameters(self, values):
        """Set controller parameters atomically; raise LearningError if refused."""
        req = SetParametersAtomically.Request(
            parameters=[parameter_message(k, v) for k, v in values.items()])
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
