"""
controller: feedback plus feedforward at the servo rate; runs trials of the task.

Wraps :class:`wirebonder_ff.core.servo.ServoController`. For every
``encoder`` sample it publishes the ``current_command`` stamped with the sample's
t_k. Between trials it regulates at the last reference value (in ``lockstep`` it
does not answer between trials, so simulated time stands still and a trial
always starts from the state the previous one left).

``~/start_trial`` (std_srvs/Trigger) starts one trial of the current task
(``task.*``) with the current feedforward (``feedforward.*``); the reply (YAML)
gives the trial id, and the whole trial is published on ``trial/record`` when it
ends (std_msgs/Float64MultiArray, rows r, y, e, f, u [m, m, m, A, A];
``layout.dim[0].label`` is a JSON object with the trial metadata; a sixth row
u_applied [A]: the current the plant reported applying in place of u). Parameter
changes are validated when set and take effect at the next trial boundary,
never in the middle of a trial. A simulated-inverse feedforward with
``feedforward.refine_iterations`` > 0 is refined on its model loop
(:mod:`wirebonder_ff.core.refined_inverse`, 0.2-2 s) in a worker thread on the
normal scheduler: ``start_trial`` answers at once (``preparing: true``) and the
trial begins at the first sample after the refinement is done (lockstep: simulated
time waits; realtime: the loop regulates meanwhile), so the servo path never
waits for it. ``reference``, ``tracking_error`` and
``feedforward`` (std_msgs/Float64) carry the trial samples live while
``monitoring.publish`` is true.

The task is the out-and-back moves of ``task.*`` (``task.kind`` moves) or, with
``task.kind`` reference, the samples of ``task.reference`` (the excitation trials
of identification; their records have ``meta['excitation']`` true and a task id
of their own, ``ref-`` and a hash of the samples). An ``ilc`` signal runs only on
the task it was set for: ``feedforward.signal`` is tagged with the task id when
it is set (a request that sets back the signal it replaced together with the task
then in effect, as after an excitation trial, gives it back its first tag), and a
trial whose task id differs from the tag is refused.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
import hashlib
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from .executors import normal_scheduling, realtime_scheduling, run_node, take
from .messages import (publish_status, record_message, record_qos, servo_qos,
                       stamp_to_ns, yaml_reply)
from .parameters import check_overrides, declare_from_table, ParameterGuard
from ..core.bases import DEFAULT_BASES
from ..core.config import feedforward_from, gains_from, servo_from, task_from
from ..core.feedforward import check_feedforward_fields, compute_feedforward
from ..core.loop_statistics import LoopStatistics
from ..core.reference import task_reference
from ..core.refined_inverse import refine_feedforward
from ..core.servo_sources import discontinuous, SourceGuard
from ..processes import CONTROLLER

__all__ = ['ControllerNode', 'trial_inputs', 'reference_task_id', 'main']

_ANY_TASK = object()  # trial_inputs without the check of the signal's task


def _feedforward_spec(values):
    return feedforward_from(values, values['feedforward.signal'])


def _check_feedforward(values):
    """Check every ``feedforward.*`` field alone (lengths: at start_trial)."""
    check_feedforward_fields(values['feedforward.mode'], values['feedforward.theta'],
                             values['feedforward.phi'], values['feedforward.bases'],
                             values['feedforward.nonlinearity'], values['feedforward.knots'],
                             values['feedforward.log_slopes'],
                             values['feedforward.coulomb_velocity'],
                             inverse=values['feedforward.inverse'],
                             current_lag=values['feedforward.current_lag'],
                             refine_iterations=values['feedforward.refine_iterations'])


def _check(values):
    """
    Cross-parameter checks that hold for every single change.

    The gains must build and every feedforward field be valid on its own. That
    ``task.distances`` and ``task.accelerations`` have equal lengths, that an
    ``ilc`` signal is as long as the task, that ``feedforward.theta`` has one
    value per ``feedforward.bases`` entry and ``feedforward.log_slopes`` one
    per ``feedforward.knots`` entry, can only hold once both are set (``ros2
    param set`` sets one at a time): ``start_trial`` refuses a trial until they do.
    """
    gains_from(values)
    _check_feedforward(values)


def reference_task_id(r):
    """Return the task id of a sampled reference: ``ref-`` and 12 hex digits of its hash."""
    data = np.ascontiguousarray(r, dtype=np.float64).tobytes()
    return 'ref-' + hashlib.sha1(data).hexdigest()[:12]


def _task(values, sample_time):
    """Return ``(task_id, r)`` of the task of ``values`` (``task.kind``)."""
    if values['task.kind'] == 'moves':
        task = task_from(values)
        return task.task_id, task_reference(task, sample_time)
    r = np.asarray(values['task.reference'], dtype=float)
    if r.size < 2:
        raise ValueError(f'task.reference has {r.size} sample(s): task.kind reference needs '
                         'at least 2 (set task.reference first, or together with task.kind)')
    return reference_task_id(r), r


def refined_later(spec):
    """Tell whether a trial's feedforward is refined off the servo thread (see above)."""
    return spec.inverse == 'simulated' and spec.refine_iterations > 0 and \
        spec.mode in ('linear', 'wiener')


def trial_inputs(values, sample_time, signal_task=_ANY_TASK, refine=True):
    """
    Build the reference and feedforward of a trial from the controller parameters.

    Parameters
    ----------
    values : dict
        The controller parameters.
    sample_time : float
        Ts [s].
    signal_task : str or None, optional
        Task id ``feedforward.signal`` was set for (None: unknown); mode ``ilc``
        is refused on any other task. Default: not checked.
    refine : bool
        False: a feedforward :func:`refined_later` is returned unrefined (its
        first-order inverse; the controller refines it in its worker).

    Returns
    -------
    tuple
        ``(task_id, r, f, clipped)``.

    Raises
    ------
    ValueError
        If the task or the feedforward does not fit (the message says why).

    """
    task_id, r = _task(values, sample_time)
    spec = _feedforward_spec(values)
    if spec.mode == 'ilc':
        if len(spec.signal) != r.size:
            raise ValueError(f'feedforward.signal has {len(spec.signal)} samples but the task '
                             f'has {r.size}')
        if signal_task is not _ANY_TASK and signal_task != task_id:
            raise ValueError(f'feedforward.signal was set for task {signal_task} but the task '
                             f'is {task_id}: a learned signal runs only on its own task '
                             '(set feedforward.signal again)')
    if not refine and refined_later(spec):
        spec = replace(spec, refine_iterations=0)
    f, clipped = compute_feedforward(spec, r, sample_time, values['servo.delay_samples'],
                                     gains_from(values), values['u_max'])
    return task_id, r, f, clipped


def _signal_hash(signal):
    return hashlib.sha1(np.ascontiguousarray(signal, dtype=np.float64).tobytes()).digest()


class ControllerNode(Node):
    """The controller node (see the module docstring)."""

    def __init__(self, name=CONTROLLER, **kwargs):
        super().__init__(name, **kwargs)
        # Parameters.
        self.values = declare_from_table(self, 'controller')
        check_overrides(self, 'controller')
        _check(self.values)
        trial_inputs(self.values, 1.0 / self.values['servo_rate_hz'])
        self._signal = (None, None)  # (hash, task id) of the current feedforward.signal
        self._replaced = (None, None, None)  # the one it replaced, and the task then
        self._task_now = self._task_id()  # the task in effect (before a request's changes)
        self._tag_signal(self._task_now)
        ParameterGuard(self, 'controller', self.values, check=_check,
                       applied=self._on_applied)
        self.mode = self.values['mode']
        self.sample_time = 1.0 / self.values['servo_rate_hz']
        self.period_ns = int(round(1e9 * self.sample_time))
        self.servo = self._build_servo()
        self._config_dirty = False
        # State of the servo path (all callbacks below share one exclusive group).
        self.trial_id = 0
        self.trials_aborted = 0
        self.last_stamp = -1
        self.last_answered = -1
        self.pending = None  # newest unanswered encoder sample (lockstep, idle)
        self._trial_first_stamp = None  # stamp of the running trial's first sample [ns]
        self.out_of_order = 0
        self.dropped_rejected = 0  # rejected samples that were not the plant's next one
        self.sources = SourceGuard({'encoder': 1, 'current_command': 1}, 'encoder')
        self.source_fault = ''  # why the servo topics are in doubt ('' = they are fine)
        self.clipped_total = 0
        self.stats = LoopStatistics()
        self._records = []
        self._waiting = []  # realtime: the encoder samples taken in one poll
        self._last_sample_time = time.monotonic()
        # Publishers, subscriptions, services.
        group = MutuallyExclusiveCallbackGroup()
        qos = servo_qos(self.mode)
        self.command_pub = self.create_publisher(JointState, 'current_command', qos)
        self.record_pub = self.create_publisher(Float64MultiArray, 'trial/record',
                                                record_qos())
        self.monitor_pubs = [self.create_publisher(Float64, topic, 10)
                             for topic in ('reference', 'tracking_error', 'feedforward')]
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        self._encoder_sub = self.create_subscription(JointState, 'encoder', self._on_encoder,
                                                     qos, callback_group=group)
        if self.mode == 'realtime':
            self.poll = self._poll  # run_nodes serves it with poll_loop
            self.poll_subscriptions = [self._encoder_sub]  # answer as soon as y_k arrives
        self.create_service(Trigger, '~/start_trial', self._start_trial,
                            callback_group=group)
        self.create_timer(0.25, self._watchdog, callback_group=group)
        self._record_gc = self.create_guard_condition(
            self._publish_records, callback_group=MutuallyExclusiveCallbackGroup())
        # The refinement of a trial's feedforward (refined_later): a worker thread on the
        # normal scheduler; its end begins the trial in the servo group.
        self._worker = ThreadPoolExecutor(1, thread_name_prefix='feedforward',
                                          initializer=normal_scheduling)
        self._preparing = None  # (future, r, f0, meta) of the trial being prepared
        self._prepared_gc = self.create_guard_condition(self._begin_prepared,
                                                        callback_group=group)
        self.create_timer(self.values['diagnostics_period'], self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self._command = JointState()
        self._command.name = ['x']
        # Commands sent ahead with every command (effort[1:]) for late ones: realtime only
        # (the lockstep plant waits for every command, nothing is ever late).
        ahead = self.values['servo.continuation_samples'] if self.mode == 'realtime' else 0
        self._continuation = [0.0] * ahead
        self._monitor = [Float64(), Float64(), Float64()]
        self.scheduling = (realtime_scheduling(self, self.values['realtime_priority'])
                           if self.mode == 'realtime' else 'SCHED_OTHER (lockstep)')
        self.get_logger().info(f'controller ready: mode {self.mode}, '
                               f'{self.values["servo_rate_hz"]:g} Hz, '
                               f'u_max {self.values["u_max"]:g} A, {self.scheduling}')

    # -- parameters -------------------------------------------------------------------
    def _build_servo(self):
        servo = servo_from(self.values, self.sample_time)
        old = getattr(self, 'servo', None)
        if old is not None:  # keep the loop state across a reconfiguration
            servo.continue_from(old)
        return servo

    @property
    def signal_task(self):
        """Task id the current feedforward.signal was set for (None: no task)."""
        return self._signal[1]

    def _task_id(self):
        """Return the task id of the current parameters (None: the task does not build)."""
        try:
            return _task(self.values, 1.0 / self.values['servo_rate_hz'])[0]
        except ValueError:
            return None

    def _tag_signal(self, before):
        """
        Tag a newly set feedforward.signal with the current task.

        A signal set back to the one it replaced, with the task back to the one
        in effect when it was replaced (an excitation trial restoring the previous
        feedforward and task), gets that one's tag back. Any other signal, also the
        same samples set again with another task (the out-and-back excitation
        trials of identification share one signal), is tagged with the current
        task (None while the task does not build: runs on no task).

        Parameters
        ----------
        before : str or None
            Task id in effect before the request that set the signal.

        """
        key = _signal_hash(self.values['feedforward.signal'])
        if key == self._replaced[0] and self._task_now == self._replaced[2]:
            tag = self._replaced[1]
        else:
            tag = self._task_now
        self._replaced, self._signal = (*self._signal, before), (key, tag)

    def _on_applied(self, changed):
        before, self._task_now = self._task_now, self._task_id()
        if 'feedforward.signal' in changed:
            self._tag_signal(before)
        if any(n.startswith(('feedback.', 'homing.')) or n in ('u_max', 'error_limit')
               for n in changed):
            self._config_dirty = True  # rebuilt at the next trial boundary

    # -- services ----------------------------------------------------------------------
    def _start_trial(self, request, response):
        if self.servo.active or self._preparing is not None:
            return yaml_reply(response, False, error='a trial is running' if self.servo.active
                              else 'a trial is being prepared (its feedforward refined)',
                              trial_id=self.trial_id)
        self._check_sources()
        if self.source_fault:
            return yaml_reply(response, False, error=f'servo topic fault: {self.source_fault}')
        values = dict(self.values)  # the snapshot this trial runs with
        try:
            task_id, r, f, clipped = trial_inputs(values, self.sample_time,
                                                  self.signal_task, refine=False)
            spec = _feedforward_spec(values)
        except ValueError as err:
            return yaml_reply(response, False, error=str(err))
        if self._config_dirty:
            self.servo = self._build_servo()
            self._config_dirty = False
        self.trial_id += 1
        self.clipped_total += clipped
        meta = {'trial_id': self.trial_id, 'task_id': task_id,
                'feedforward': values['feedforward.mode'], 'clipped': clipped,
                'theta': list(values['feedforward.theta']), 'phi': values['feedforward.phi']}
        if tuple(values['feedforward.bases']) != DEFAULT_BASES or \
                values['feedforward.nonlinearity'] != 'atanh':
            meta.update(bases=list(values['feedforward.bases']),
                        nonlinearity=values['feedforward.nonlinearity'])
        if values['feedforward.inverse'] != 'bases':
            meta['inverse'] = values['feedforward.inverse']
        if values['task.kind'] == 'reference':
            meta['excitation'] = True
        preparing = refined_later(spec)
        if preparing:
            future = self._worker.submit(
                refine_feedforward, spec, f, r, self.sample_time, gains_from(values),
                values['servo.delay_samples'], values['u_max'])
            self._preparing = (future, r, f, meta)
            future.add_done_callback(lambda _: self._prepared_gc.trigger())
        else:
            self._begin(r, f, meta)
        return yaml_reply(response, True, trial_id=self.trial_id, task_id=task_id,
                          samples=int(r.size), duration_s=float(r.size * self.sample_time),
                          feedforward=values['feedforward.mode'], clipped=clipped,
                          preparing=preparing)

    def _begin_prepared(self):
        """Begin the trial whose feedforward the worker refined (the servo group)."""
        if self._preparing is None or not self._preparing[0].done():
            return
        future, r, f, meta = self._preparing
        self._preparing = None
        try:
            f, refinement = future.result()
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            # The model loop refused (e.g. its NOILC closed loop is not stable): the
            # trial runs the first-order inverse, and its record says why.
            meta['refine_error'] = str(err)
            self.get_logger().warning(f'trial {meta["trial_id"]}: the refinement of the '
                                      f'feedforward failed ({err}); first order used')
        else:
            rms = refinement.model_rms
            meta['refined'] = {'iterations': max(len(rms) - 1, 0),
                               'model_rms': rms[-1] if rms else None,
                               'stopped': refinement.stopped}
        self._begin(r, f, meta)

    def _begin(self, r, f, meta):
        """Begin a trial at the next sample (lockstep: answer the one the plant waits on)."""
        self.servo.begin_trial(r, f, meta)
        self._trial_start = time.monotonic()
        self._trial_first_stamp = None
        if self.pending is not None:  # lockstep: answer the sample the plant waits on
            msg, self.pending = self.pending, None
            self._on_encoder(msg)

    def destroy_node(self):
        """Drop a refinement in progress, then destroy the node."""
        self._worker.shutdown(wait=False, cancel_futures=True)
        return super().destroy_node()

    # -- servo path -------------------------------------------------------------------
    def _on_encoder(self, msg, answer=True):
        """
        Answer one encoder sample (``answer`` false: step and record it, publish nothing).

        The plant reports in ``effort[0]`` the command it applied over the last
        interval (in place of the command of d + 1 samples before): recorded in
        the ``u_applied`` row, and a sample whose command the plant did not apply
        (it came too late, realtime) is counted late (``meta['late']``).
        """
        t_ns = stamp_to_ns(msg.header.stamp)
        y = msg.position[0] if len(msg.position) else math.nan
        if not math.isfinite(y) and not self._plant_sample(t_ns):
            # Rejected and not the sample the plant is due to send: whoever sent it,
            # it moves neither the plant's time (last_stamp, pending) nor a trial.
            self.dropped_rejected += 1
            return
        first = self._trial_first_stamp
        if self.servo.active and t_ns < (self.last_stamp if first is None else first):
            # The trial ran on the old plant's last sample, or was to start on it.
            self._plant_restarted(t_ns)
        elif discontinuous(self.last_stamp, t_ns) and self._stamp_jump(t_ns):
            return
        if t_ns < self.last_stamp - 1 and not self.servo.active:
            # Time went back while idle: the plant was restarted. Follow it.
            self.get_logger().warning(
                f'encoder time went back from {self.last_stamp * 1e-9:.6f} s to '
                f'{t_ns * 1e-9:.6f} s while idle: plant restarted, following it')
            self.last_stamp = self.last_answered = -1
        if t_ns <= self.last_stamp:
            if t_ns == self.last_answered:  # duplicate (heartbeat): answer again
                self._publish_command(t_ns, self.servo.last_command)
            else:
                self.out_of_order += 1
            return
        previous, self.last_stamp = self.last_stamp, t_ns
        servo = self.servo
        self._last_sample_time = time.monotonic()
        if servo.active and previous >= 0 and t_ns - previous > self.period_ns:
            servo.count_lost((t_ns - previous) // self.period_ns - 1)
            if not servo.active:  # the trial's last samples were lost
                self._finish_trial()
        if self.mode == 'lockstep' and not servo.active:
            self.pending = msg  # time stands still until the next trial
            self.last_stamp = t_ns - 1
            return
        in_trial = servo.active
        if in_trial and self._trial_first_stamp is None:
            self._trial_first_stamp = t_ns
        recording = servo.recording
        k = servo.sample_in_trial
        if self.source_fault or (self.mode == 'realtime' and
                                 not self.sources.settled(self._last_sample_time)):
            u = servo.coast(y)  # the reading may not be the plant's: hold safe
        else:
            # The plant reports the current applied over [t_k-1, t_k] (command k - 1 - d).
            u = servo.step(y, msg.effort[0] if len(msg.effort) else None)
        if answer:
            self._publish_command(t_ns, u)
            self.stats.tick(time.monotonic())
        if in_trial:
            if answer and self.values['monitoring.publish'] and recording:
                self._monitor_sample(k)  # live view: the answered samples
            if not servo.active:
                self._finish_trial()

    def _plant_sample(self, t_ns):
        """Tell whether ``t_ns`` is the stamp the plant sends next in a trial (or again)."""
        if t_ns == self.last_answered:
            return True
        return self.servo.active and self.last_stamp >= 0 and \
            t_ns == self.last_stamp + self.period_ns

    def _stamp_jump(self, t_ns):
        """
        Handle a stamp that does not continue the plant's sequence; True: drop the sample.

        Idle, it is followed (a restarted plant); two within the guard's window are
        interleaved sources. In a trial it is never followed: the trial is aborted.
        """
        self.sources.discontinuity(time.monotonic())
        if not self.servo.active:
            self._update_fault()
            return False
        self._abort_for(f'encoder stamp jumped from {self.last_stamp * 1e-9:.6f} s to '
                        f'{t_ns * 1e-9:.6f} s during the trial: another source on encoder?')
        return True

    def _abort_for(self, reason):
        """Abort the running trial for ``reason`` (the command ramps to zero)."""
        if self.servo.recording or self.servo.homing_active:
            self.servo.abort(reason)
            self.get_logger().error(f'trial {self.trial_id} aborted: {reason}')

    def _check_sources(self):
        """Count the publishers of the servo topics (slow timer, never per sample)."""
        sources = self.sources
        sources.publishers('encoder', self.count_publishers(self._encoder_sub.topic_name))
        sources.publishers('current_command',
                           self.count_publishers(self.command_pub.topic_name))
        self._update_fault()

    def _update_fault(self):
        """Log and act when the servo topic fault changes."""
        reason = self.sources.reason(time.monotonic())
        if reason and reason != self.source_fault:
            self.get_logger().error(f'servo topic fault: {reason}; trials refused, the '
                                    'command ramped to zero and held there')
        elif self.source_fault and not reason:
            self.get_logger().info('servo topics have one source again: trials allowed')
            # The waiting sample and the plant time followed may be the intruder's: forget
            # them; the plant's next sample (lockstep: its heartbeat) is followed afresh.
            self.pending = None
            self.last_stamp = self.last_answered = -1
        self.source_fault = reason
        if reason and self.servo.active:
            self._abort_for(f'servo topic fault: {reason}')

    def _plant_restarted(self, t_ns):
        """
        End the running trial at once: a stamp older than its first sample came.

        The plant was restarted (its time starts from 0 again) just before the
        trial started, so the trial answered the old plant's last sample (or,
        before the trial's first sample, a stamp older than the last one came).
        Older stamps newer than the trial's first are out of order and ignored
        instead.
        """
        first = self._trial_first_stamp
        since = (f'before the first sample of the trial at {first * 1e-9:.6f} s' if first
                 is not None else f'before the last sample at {self.last_stamp * 1e-9:.6f} s')
        self.servo.stall(f'plant restarted: encoder time went back to {t_ns * 1e-9:.6f} s, '
                         f'{since}')
        self.get_logger().error(f'trial {self.trial_id} aborted: the plant was restarted')
        self._trial_first_stamp = None
        self._finish_trial()

    def _poll(self):
        """
        Take the waiting encoder samples (realtime); True if any.

        Every one is stepped and recorded in order (the feedback sees every
        sample, the record loses none). Only the samples whose command can still
        reach the plant in time are answered: the newest d (the plant applies the
        answer to y_k from t_k+d on); an older one's command would come too late,
        and the plant holds the newest it has (reported back as ``u_applied``).
        """
        msg = take(self._encoder_sub)
        if msg is None:
            return False
        waiting = self._waiting
        while msg is not None:
            waiting.append(msg)
            msg = take(self._encoder_sub)
        newest = stamp_to_ns(waiting[-1].header.stamp)
        horizon = self.servo.delay_samples * self.period_ns
        for msg in waiting:
            self._on_encoder(msg, answer=newest - stamp_to_ns(msg.header.stamp) < horizon)
        waiting.clear()
        return True

    def _watchdog(self):
        """Check the servo topics' sources; abort a trial whose samples stopped coming."""
        self._check_sources()
        if not self.servo.active:
            return
        silent = time.monotonic() - self._last_sample_time
        if silent > self.values['stall_timeout']:
            self.servo.stall()
            self.get_logger().error(f'trial {self.trial_id} aborted: no encoder sample for '
                                    f'{silent:.2f} s')
            self._finish_trial()

    def _publish_command(self, t_ns, u):
        msg = self._command
        msg.header.stamp.sec = t_ns // 1_000_000_000
        msg.header.stamp.nanosec = t_ns % 1_000_000_000
        cont = self._continuation
        if cont:
            self.servo.continuation(cont)
            msg.effort = [u, *cont]
        else:
            msg.effort = [u]
        self.command_pub.publish(msg)
        self.last_answered = t_ns

    def _monitor_sample(self, k):
        for pub, msg, value in zip(self.monitor_pubs, self._monitor,
                                   self.servo.trial_sample(k)):
            msg.data = value
            pub.publish(msg)

    def _finish_trial(self):
        record = self.servo.take_record()
        if record is None:
            return
        record.meta['wall_seconds'] = time.monotonic() - self._trial_start
        if record.meta.get('aborted'):
            self.trials_aborted += 1
            self.get_logger().error(
                f'trial {record.meta["trial_id"]} aborted ({record.meta.get("abort_reason")}, '
                f'error_limit {self.values["error_limit"]:g} m); command ramped to zero')
        self._records.append(record)
        self._record_gc.trigger()  # publish outside the servo path

    def _publish_records(self):
        while self._records:
            record = self._records.pop(0)
            self.record_pub.publish(record_message(record))
            self.get_logger().info(
                f'trial {record.meta["trial_id"]} done: {record.meta["samples"]} samples, '
                f'rms error {record.rms_error:.4g} m')

    # -- diagnostics ------------------------------------------------------------------
    def _publish_diagnostics(self):
        s = self.stats.summary(self.sample_time)
        level, message = DiagnosticStatus.OK, 'ok'
        rejected = self.servo.rejected_total + self.dropped_rejected
        if rejected or self.out_of_order:
            level, message = DiagnosticStatus.WARN, 'rejected or out-of-order encoder samples'
        if self.trials_aborted:
            level, message = DiagnosticStatus.ERROR, 'a trial was aborted (error limit)'
        if self.source_fault:
            level, message = DiagnosticStatus.ERROR, f'servo topic fault: {self.source_fault}'
        values = dict(mode=self.mode, scheduling=self.scheduling,
                      trials=self.trial_id, trial_active=self.servo.active,
                      aborted_trials=self.trials_aborted, rejected_samples=rejected,
                      out_of_order_samples=self.out_of_order,
                      servo_topic_fault=self.source_fault,
                      encoder_publishers=self.sources.counts['encoder'],
                      command_publishers=self.sources.counts['current_command'],
                      stamp_discontinuities=self.sources.discontinuities,
                      clipped_feedforward_samples=self.clipped_total,
                      feedforward=self.values['feedforward.mode'], **s)
        publish_status(self, self.diag_pub, 'servo loop', level, message, values)


def main(args=None):
    """Run the controller node."""
    return run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
