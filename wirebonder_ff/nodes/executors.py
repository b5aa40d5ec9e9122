"""
Scheduling and executor loops of the node processes.

:func:`run_nodes` runs nodes until SIGINT or SIGTERM: the servo path on the main
thread (realtime nodes through :func:`poll_loop`, which takes messages directly
with :func:`take`), long-running learner calls on a background executor;
:func:`realtime_scheduling` puts a servo process under SCHED_FIFO.
"""

import math
import time

__all__ = ['realtime_scheduling', 'normal_scheduling', 'take', 'take_with_info',
           'poll_loop', 'run_nodes', 'run_node']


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


def normal_scheduling():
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


#: Executor turns (of ``spin_period``) without a gap before it runs regardless.
STARVED_TURNS = 5


def poll_loop(nodes, executor, spin_period=0.02, spin_margin=5e-5, spin_budget=5e-4):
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
    before the next deadline: at most 40 % of the shortest ``poll_period`` of
    the nodes (a 2 kHz loop never has 0.5 ms to spare). An executor that found
    no such gap for ``STARVED_TURNS`` turns runs anyway: a missed deadline is
    counted by the servo path, a starved executor would leave services,
    parameters and diagnostics unanswered for as long as the loop runs.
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
    periods = [n.poll_period for n in nodes if getattr(n, 'poll_period', None)]
    if periods:
        spin_budget = min(spin_budget, 0.4 * min(periods))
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
        starved = now >= next_spin + STARVED_TURNS * spin_period
        if now >= next_spin and (due - now > spin_budget or starved):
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

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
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
            back = _spin_in_background(back_nodes)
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


def _spin_in_background(nodes):
    """Spin ``nodes`` in a multi-threaded executor on a thread of its own; return it."""
    import threading

    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(num_threads=4)
    for node in nodes:
        executor.add_node(node)

    def spin():
        normal_scheduling()  # learning must not compete with the servo loop
        executor.spin()

    threading.Thread(target=spin, daemon=True, name='background').start()
    return executor


def run_node(factory, args=None, background=False):
    """Run one node, on the main thread or (``background``) multi-threaded."""
    if background:
        return run_nodes([], args, background=[factory])
    return run_nodes([factory], args)
