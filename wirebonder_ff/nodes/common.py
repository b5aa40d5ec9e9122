"""
What the three nodes share: parameters from the core table, QoS, statistics, replies.

Parameters are declared from :data:`wirebonder_ff.core.config.PARAMETERS` with
descriptors (description and range) and validated in one on-set callback per
node that refuses a whole request, with a reason naming the parameter, the value
and the allowed range, before anything is applied.
"""

import json
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
import yaml

from ..core.config import PARAMETERS, check_value

__all__ = ['declare_from_table', 'parameter_values', 'ParameterGuard', 'servo_qos',
           'record_qos', 'LoopStatistics', 'yaml_reply', 'stamp_to_ns', 'ns_to_stamp',
           'run_node', 'run_nodes', 'check_overrides', 'publish_status',
           'realtime_scheduling', 'take', 'take_with_info', 'poll_loop']

_ALWAYS_READ_ONLY = {
    'plant_simulator': {'mode', 'servo_rate_hz', 'realtime_priority', 'mass',
                        'motor_constant', 'damping', 'i_max', 'noise_std',
                        'encoder_resolution', 'flex_frequency_hz', 'flex_damping', 'seed',
                        'brake_damping'},
    'controller': {'mode', 'servo_rate_hz', 'realtime_priority'},
}


def _descriptor(table, spec):
    read_only = spec.name in _ALWAYS_READ_ONLY.get(table, ())
    text = spec.description
    if spec.choices:
        text += f' ({" | ".join(spec.choices)})'
    desc = ParameterDescriptor(description=text, read_only=read_only)
    default = spec.default
    if isinstance(default, bool) or isinstance(default, (str, list)):
        if isinstance(default, list) and math.isfinite(spec.low):
            desc.additional_constraints = f'each value in [{spec.low:g}, {spec.high:g}], ' \
                f'at most {spec.max_length} values'
        return desc
    if isinstance(default, int):
        desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                           step=1)]
    elif math.isfinite(spec.low) and math.isfinite(spec.high):
        desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                        to_value=float(spec.high), step=0.0)]
    return desc


def declare_from_table(node, table):
    """
    Declare every parameter of a node from the core table.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.
    table : str
        Key of :data:`PARAMETERS` (``plant_simulator``, ``controller``, ``ilc_learner``).

    Returns
    -------
    dict
        ``{name: value}`` after overrides from ``--params-file`` / ``-p``.

    Raises
    ------
    ValueError
        If an override is invalid (the node must not start with it).

    """
    values = {}
    for spec in PARAMETERS[table]:
        param = node.declare_parameter(spec.name, spec.default, _descriptor(table, spec))
        values[spec.name] = check_value(table, spec.name, _plain(param.value))
    return values


def _plain(value):
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return [v for v in value]
    return value


def parameter_values(params):
    """Return ``{name: plain value}`` of a list of rclpy Parameters."""
    return {p.name: _plain(p.value) for p in params}


class ParameterGuard:
    """
    The on-set callback of a node: validate a whole request, then hand it on.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.
    table : str
        Key of :data:`PARAMETERS`.
    values : dict
        The node's current values; updated in place on success.
    check : callable, optional
        ``check(candidate_values) -> None`` raising ValueError for cross-parameter
        problems (e.g. a task that does not build).
    applied : callable, optional
        ``applied(changed_names)`` after a successful change.

    """

    def __init__(self, node, table, values, check=None, applied=None):
        self.node = node
        self.table = table
        self.values = values
        self.check = check
        self.applied = applied
        self._pending_changed = ()
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def _on_set(self, params):
        names = {spec.name for spec in PARAMETERS[self.table]}
        candidate = dict(self.values)
        try:
            for p in params:
                if p.name not in names:
                    continue  # e.g. use_sim_time: rclpy's own
                candidate[p.name] = check_value(self.table, p.name, _plain(p.value))
            if self.check is not None:
                self.check(candidate)
        except ValueError as err:
            self.node.get_logger().warning(f'parameter change refused: {err}')
            return SetParametersResult(successful=False, reason=str(err))
        self._candidate = candidate
        self._pending_changed = tuple(p.name for p in params if p.name in names)
        return SetParametersResult(successful=True)

    def _post_set(self, params):
        changed = self._pending_changed
        if changed:
            self.values.update({k: self._candidate[k] for k in changed})
            if self.applied is not None:
                self.applied(changed)
        self._pending_changed = ()


def servo_qos(mode):
    """
    Return the QoS of ``encoder`` and ``current_command``.

    Lockstep must not lose a sample (reliable, a short queue); realtime wants the
    newest sample and no retransmission of stale ones (best effort, depth 1).
    """
    if mode == 'lockstep':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.BEST_EFFORT)


def record_qos():
    """Return the QoS of trial records: reliable, kept for a late-joining learner."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=4,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stamp_to_ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(stamp, t_ns):
    """Write integer nanoseconds into a builtin_interfaces/Time in place."""
    stamp.sec = t_ns // 1_000_000_000
    stamp.nanosec = t_ns % 1_000_000_000


class LoopStatistics:
    """
    Period and latency statistics of a servo loop in preallocated ring buffers.

    Parameters
    ----------
    capacity : int
        Number of recent samples kept for the percentiles.

    """

    def __init__(self, capacity=8192):
        self._period = np.zeros(capacity)
        self._latency = np.zeros(capacity)
        self._n_period = 0
        self._n_latency = 0
        self._last = None
        self.samples = 0
        self.window_start = time.monotonic()
        self.window_samples = 0

    def tick(self, now):
        """Record one loop iteration at monotonic time ``now`` [s]."""
        if self._last is not None:
            self._period[self._n_period % self._period.size] = now - self._last
            self._n_period += 1
        self._last = now
        self.samples += 1
        self.window_samples += 1

    def latency(self, seconds):
        """Record one latency [s], e.g. from a deadline to the command's arrival."""
        self._latency[self._n_latency % self._latency.size] = seconds
        self._n_latency += 1

    def summary(self, nominal_period):
        """
        Return rate and jitter figures for diagnostics, and reset the rate window.

        Parameters
        ----------
        nominal_period : float
            The loop's nominal period [s].

        Returns
        -------
        dict
            ``rate_hz``, ``jitter_us_p50``, ``jitter_us_p99``, ``jitter_us_max``,
            ``latency_us_p99`` (where available).

        """
        now = time.monotonic()
        span = now - self.window_start
        out = {'rate_hz': self.window_samples / span if span > 0 else 0.0,
               'samples': self.samples}
        self.window_start, self.window_samples = now, 0
        n = min(self._n_period, self._period.size)
        if n:
            jitter = np.abs(self._period[:n] - nominal_period) * 1e6
            out.update(jitter_us_p50=float(np.percentile(jitter, 50)),
                       jitter_us_p99=float(np.percentile(jitter, 99)),
                       jitter_us_max=float(np.max(jitter)))
        n = min(self._n_latency, self._latency.size)
        if n:
            out['latency_us_p99'] = float(np.percentile(self._latency[:n], 99) * 1e6)
        return out


def publish_status(node, publisher, what, level, message, values):
    """
    Publish one diagnostic_msgs/DiagnosticArray with a single status.

    Parameters
    ----------
    node : rclpy.node.Node
        The reporting node (its name and namespace label the status).
    publisher : rclpy.publisher.Publisher
        Publisher of ``diagnostics``.
    what : str
        What the status is about, e.g. ``servo loop``.
    level : bytes
        ``DiagnosticStatus.OK``, ``WARN`` or ``ERROR``.
    message : str
        One-line summary.
    values : dict
        Key-value pairs (floats to 6 significant digits).

    """
    status = DiagnosticStatus(level=level, name=f'{node.get_name()}: {what}', message=message,
                              hardware_id=node.get_namespace())
    status.values = [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
                     for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status = [status]
    publisher.publish(msg)


def yaml_reply(response, success, **fields):
    """
    Fill a std_srvs/Trigger response with a YAML message a person reads.

    Parameters
    ----------
    response : std_srvs.srv.Trigger.Response
        The response to fill.
    success : bool
        Whether the call did what it was asked.
    **fields
        Content of the message (numbers, strings, lists, dicts).

    Returns
    -------
    std_srvs.srv.Trigger.Response
        The response.

    """
    response.success = bool(success)
    response.message = yaml.safe_dump(_jsonable(fields), sort_keys=False,
                                      default_flow_style=None, width=100).rstrip()
    return response


def _jsonable(value):
    return json.loads(json.dumps(value, default=_default))


def _default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def check_overrides(node, table, extra=()):
    """
    Warn about parameters in ``--params-file`` / ``-p`` that the node does not have.

    rclpy ignores an override for a parameter that is never declared; a typo in
    a configuration file must not go unnoticed. It is a warning, not a refusal,
    because wildcard blocks (``/**:``) and process-wide ``-p`` legitimately carry
    other nodes' parameters.

    Returns
    -------
    list of str
        The unknown names.

    """
    known = {spec.name for spec in PARAMETERS[table]} | set(extra) | {'use_sim_time'}
    unknown = sorted(set(node._parameter_overrides) - known)
    if unknown:
        node.get_logger().warning(
            f'ignoring parameter(s) this node does not have: {", ".join(unknown)} '
            '(a typo? fine if they belong to another node of a wildcard block)')
    return unknown


def realtime_scheduling(node, priority):
    """
    Put every thread of this process (the servo loop and the middleware's) under SCHED_FIFO.

    What a servo loop on a general-purpose kernel needs to keep its deadlines
    when other processes want the cores (ros2_control's controller manager does
    the same, priority 50). Threads started later inherit the policy; the
    learner's thread gives it up (:func:`run_nodes`). Where the kernel refuses
    (no CAP_SYS_NICE) the process stays on the normal scheduler and says so.

    Parameters
    ----------
    node : rclpy.node.Node
        For the log.
    priority : int
        SCHED_FIFO priority 1..99; 0 leaves the scheduler alone.

    Returns
    -------
    str
        The scheduling now in force, for diagnostics.

    """
    import os
    if priority <= 0:
        return 'SCHED_OTHER'
    try:
        for tid in os.listdir('/proc/self/task'):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        node.get_logger().warning(f'realtime_priority {priority}: SCHED_FIFO refused ({err}); '
                                  'running on the normal scheduler, deadlines may be missed')
        return f'SCHED_OTHER (SCHED_FIFO {priority} refused: {err})'
    return f'SCHED_FIFO {priority}'


def _normal_scheduling():
    """Put the calling thread back on the normal scheduler (a no-op where it is)."""
    import os
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def take(subscription):
    """
    Take one waiting message from a subscription without the executor.

    Returns
    -------
    object or None
        The message, or None if none is waiting (costs about 2 us).

    """
    got = take_with_info(subscription)
    return None if got is None else got[0]


def take_with_info(subscription):
    """
    Take one waiting message and its message info without the executor.

    Returns
    -------
    tuple or None
        ``(message, info)``, info a dict with ``received_timestamp`` (ns on
        the system clock), or None if no message is waiting.

    """
    with subscription.handle:
        return subscription.handle.take_message(subscription.msg_type, False)


def poll_loop(nodes, executor, spin_period=0.02, spin_margin=2e-4, spin_budget=5e-4):
    """
    Serve realtime servo paths from a wait set of their own, the executor in between.

    rclpy's executor costs about 0.2 ms per wake-up (it rebuilds its wait set),
    a fifth of a 1 kHz period. Here each node's ``poll()`` takes its messages
    directly (:func:`take`), keeps its own deadlines and returns True when it
    did work. When nothing is due the thread blocks (no busy polling, which on
    two cores starves the middleware's receive threads) in one wait on the
    nodes' ``poll_subscriptions`` until a message arrives, or sleeps, until
    ``spin_margin`` seconds before the earliest ``poll_deadline()`` (monotonic
    seconds, or None; the last stretch is spun, as a sleep overshoots by about
    0.1 ms here) or the next executor turn. The executor runs the other
    callbacks (services, parameters, timers) without waiting about once every
    ``spin_period`` seconds, and only with ``spin_budget`` seconds to spare
    before the next deadline.
    """
    import gc

    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    subscriptions = [s for n in nodes for s in getattr(n, 'poll_subscriptions', ())]
    deadlines = [n.poll_deadline for n in nodes if getattr(n, 'poll_deadline', None)]
    context = nodes[0].context
    wait_set = (_rclpy.WaitSet(len(subscriptions), 0, 0, 0, 0, 0, context.handle)
                if subscriptions else None)
    handles = [s.handle for s in subscriptions]
    gc.freeze()  # start-up objects out of the collector's way: shorter pauses in the loop
    next_spin = time.monotonic() + spin_period
    while rclpy.ok():
        worked = False
        for node in nodes:
            worked = node.poll() or worked
        if worked:
            continue
        now = time.monotonic()
        due = math.inf
        for deadline in deadlines:
            t = deadline()
            if t is not None and t < due:
                due = t
        if now >= next_spin and due - now > spin_budget:
            executor.spin_once(timeout_sec=0.0)
            next_spin = time.monotonic() + spin_period
            continue
        # Finite: either the executor's turn is ahead, or it waits for a deadline.
        wake = min(due - spin_margin, next_spin if next_spin > now else math.inf)
        if wake <= now:
            continue  # spin to the deadline
        if not handles:  # deadlines only
            time.sleep(wake - now)
            continue
        wait_set.clear_entities()
        for handle in handles:
            with handle:
                wait_set.add_subscription(handle)
        wait_set.wait(int((wake - now) * 1e9))


def run_nodes(factories, args=None, background=()):
    """
    Run nodes until SIGINT or SIGTERM.

    The nodes of ``factories`` share one single-threaded executor on the main
    thread (the servo path: no thread hand-over per sample); nodes with a
    ``poll()`` method (plant and controller in realtime mode) are served by
    :func:`poll_loop` instead. The nodes of ``background`` (the learner, whose service calls run
    long) get a multi-threaded executor on a thread of their own. rclpy's own
    signal handler is off: both signals raise KeyboardInterrupt in the main
    thread, whose executor waits are bounded, so the nodes (and any loop of
    theirs, via ``close()``) shut down in order.

    Parameters
    ----------
    factories : sequence of callable
        Build the main-thread nodes (after ``rclpy.init``).
    args : list of str, optional
        Command-line arguments (``--ros-args ...``).
    background : sequence of callable
        Build the nodes of the background executor.

    Returns
    -------
    int
        Exit code: 0 on a clean shutdown, 1 if a node could not start.

    """
    import signal
    import threading

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                                 SingleThreadedExecutor)
    from rclpy.signals import SignalHandlerOptions

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)  # also when started with SIGINT ignored
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes, back_nodes = [], []
    executor = back = None
    try:
        try:
            nodes = [factory() for factory in factories]
            back_nodes = [factory() for factory in background]
        except (ValueError, ParameterException) as err:
            print(f'[ERROR] cannot start: {err}', flush=True)
            return 1
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        if back_nodes:
            back = MultiThreadedExecutor(num_threads=4)
            for node in back_nodes:
                back.add_node(node)

            def spin_background():
                _normal_scheduling()  # learning must not compete with the servo loop
                back.spin()

            threading.Thread(target=spin_background, daemon=True, name='background').start()
        servo = [n for n in nodes if getattr(n, 'poll', None) is not None]
        if servo:
            poll_loop(servo, executor)
        while rclpy.ok():  # a bounded wait, so the signal handler gets to run
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for ex in (back, executor):
            if ex is not None:
                ex.shutdown(timeout_sec=2.0)
        for node in nodes + back_nodes:
            if hasattr(node, 'close'):
                node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def run_node(factory, args=None, background=False):
    """Run one node, on the main thread or (``background``) multi-threaded."""
    if background:
        return run_nodes([], args, background=[factory])
    return run_nodes([factory], args)
