"""
The raw rclpy ping-pong: the floor the node set's servo loop is measured against.

Two plain rclpy processes (the hidden subcommand ``_pingpong``, :func:`pingpong_main`)
exchange the servo topics' message type with their QoS: ``echo`` answers every
``encoder`` sample with a ``current_command`` of the same stamp; ``drive`` publishes
sample k, waits for its answer, publishes k + 1 (:class:`Drive`), or publishes on
absolute deadlines like the plant (:meth:`Drive.periodic`). The parent side starts
them in a :class:`~wirebonder_ff.benchmarks.common.RosPhase`: :class:`RawPingPong`
measures bursts that can alternate with other measurements, :func:`raw_periodic`
the realtime floor.
"""

import json
import subprocess
import sys
import time

import numpy as np

from .common import last_json, RosPhase

__all__ = ['Echo', 'Drive', 'pingpong_main', 'RawPingPong', 'raw_round_trip', 'raw_periodic']

_CHILD = [sys.executable, '-m', 'wirebonder_ff.benchmarks', '_pingpong']


class Echo:
    """The answering side: every ``encoder`` sample back as ``current_command``."""

    def __init__(self, node, qos):
        from sensor_msgs.msg import JointState

        self.msg = JointState()
        self.msg.name = ['x']
        self.pub = node.create_publisher(JointState, 'current_command', qos)
        node.create_subscription(JointState, 'encoder', self.on_encoder, qos)

    def on_encoder(self, sample):
        """Answer a sample with its stamp."""
        self.msg.header.stamp = sample.header.stamp
        self.msg.effort = [sample.position[0] if len(sample.position) else 0.0]
        self.pub.publish(self.msg)


class Drive:
    """
    The driving side: sample k out, its answer back, sample k + 1 out.

    A burst (:meth:`burst`) runs ``warmup`` seconds, then counts round trips for its
    seconds; between bursts answers are ignored (``end`` is set).
    """

    def __init__(self, node, qos, args):
        from sensor_msgs.msg import JointState

        from ..nodes.messages import ns_to_stamp, stamp_to_ns

        self._ns_to_stamp, self._stamp_to_ns = ns_to_stamp, stamp_to_ns
        self.args = args
        # Stamps of the samples: the rate's period when periodic, else 0.5 ms apart.
        self.period_ns = int(round(1e9 / args.rate)) if args.rate > 0 else 500_000
        self.msg = JointState()
        self.msg.name = ['x']
        self.k = self.k0 = 0
        self.sent, self.end, self.seconds = 0.0, 0.0, args.seconds
        self.first = self.start = None
        self.rtts = []
        self.pub = node.create_publisher(JointState, 'encoder', qos)
        self.sub = node.create_subscription(JointState, 'current_command', self.on_command,
                                            qos)
        node.create_timer(0.05, self.resend)

    def send(self):
        """Publish sample k."""
        self._ns_to_stamp(self.msg.header.stamp, self.k * self.period_ns)
        self.msg.position = [1e-9 * self.k]
        self.pub.publish(self.msg)
        self.sent = time.monotonic()

    def on_command(self, reply):
        """Count the answer of sample k and send k + 1 (warm-up, window, end)."""
        if self.end is not None or \
                self._stamp_to_ns(reply.header.stamp) != self.k * self.period_ns:
            return
        now = time.monotonic()
        self.k += 1
        if self.start is not None:
            self.rtts.append(now - self.sent)
        if self.first is None:
            self.first = now
        elif self.start is None and now - self.first >= self.args.warmup:
            self.start, self.k0 = now, self.k
        elif self.start is not None and now - self.start >= self.seconds:
            self.end = now
            return
        self.send()

    def resend(self):
        """Start when matched; repeat a sample whose answer got lost."""
        if self.end is None and self.pub.get_subscription_count() > 0 and \
                self.sub.get_publisher_count() > 0 and time.monotonic() - self.sent > 0.2:
            self.send()

    def burst(self, executor, seconds):
        """Measure round trips for ``seconds`` (after the warm-up); return the figures."""
        self.first = self.start = self.end = None
        self.seconds, self.sent = seconds, 0.0
        self.rtts.clear()
        deadline = time.monotonic() + seconds + self.args.warmup + 60.0
        while self.end is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if self.end is None:
            return {'error': 'no round trips'}
        trips = self.k - self.k0
        span = self.end - self.start
        out = {'round_trips': trips, 'seconds': span, 'round_trip_hz': trips / span}
        if self.rtts:
            us = np.asarray(self.rtts) * 1e6
            out.update(rtt_us_p50=float(np.percentile(us, 50)),
                       rtt_us_p99=float(np.percentile(us, 99)), rtt_us_max=float(us.max()))
        return out

    def periodic(self, node, executor, seconds):
        """
        Like the plant: sleep to an absolute deadline, take the answers, send k.

        A sample is late when the answer to sample k - d (``--delay``) has not
        come by deadline k, as the plant applies it (d = 1: the previous sample's).
        """
        from ..nodes.executors import take

        ns_to_stamp, stamp_to_ns = self._ns_to_stamp, self._stamp_to_ns

        period = 1.0 / self.args.rate
        n = int(round(seconds / period))
        late = overruns = missed = 0
        delay = max(int(getattr(self.args, 'delay', 1)), 1)
        newest = -1  # stamp of the newest answer taken [ns]
        while self.pub.get_subscription_count() == 0 or self.sub.get_publisher_count() == 0:
            executor.spin_once(timeout_sec=0.05)
        executor.remove_node(node)  # take() only from here on
        due = time.monotonic() + self.args.warmup
        first = int(self.args.warmup / period)
        for k in range(first + n + 1):
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
                now = time.monotonic()
            got = take(self.sub)
            while got is not None:
                newest = max(newest, stamp_to_ns(got.header.stamp))
                got = take(self.sub)
            if k > first:
                over = now - due > 0.5 * period
                behind = newest < (k - delay) * self.period_ns  # as the plant: d periods
                overruns += over
                late += behind
                missed += over or behind
            ns_to_stamp(self.msg.header.stamp, k * self.period_ns)
            self.msg.position = [0.0]
            self.pub.publish(self.msg)
            due += period
        executor.add_node(node)
        return {'samples': n, 'late_fraction': late / n, 'overrun_fraction': overruns / n,
                'miss_fraction': missed / n,
                'round_trips': n, 'seconds': n * period, 'round_trip_hz': self.args.rate}


def _executor(kind):
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == 'multi':
        return MultiThreadedExecutor(num_threads=4)
    return SingleThreadedExecutor()


def _serve(args, node, executor, side):
    """Run the side: echo until shut down, one burst, periodic, or bursts on command."""
    import rclpy

    if args.role == 'echo':
        while rclpy.ok():  # spin_once: the events executor's spin() ignores SIGINT
            executor.spin_once(timeout_sec=0.1)
        return 0
    if args.rate > 0:
        print(json.dumps(side.periodic(node, executor, args.seconds)), flush=True)
        return 0
    if not args.commands:
        result = side.burst(executor, args.seconds)
        print(json.dumps(result), flush=True)
        return 0 if 'error' not in result else 1
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] == 'quit':
            break
        print(json.dumps(side.burst(executor, float(words[1]))), flush=True)
    return 0


def pingpong_main(args):
    """
    Run one side of the raw rclpy ping-pong (hidden subcommand ``_pingpong``).

    ``drive`` prints one JSON line per burst: one burst of ``--seconds`` (after
    ``--warmup``), or with ``--commands`` one per ``run SECONDS`` line read from
    stdin (until ``quit`` or end of input), so bursts can alternate with other
    measurements while the processes stay matched; with ``--rate`` one periodic run.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..nodes.messages import servo_qos

    rclpy.init()
    node = rclpy.create_node(f'pingpong_{args.role}')
    qos = servo_qos(args.qos)
    if args.priority:
        from ..nodes.executors import realtime_scheduling
        realtime_scheduling(node, args.priority)
    side = Echo(node, qos) if args.role == 'echo' else Drive(node, qos, args)
    # The executor last: the events executor only sees entities that exist when added.
    executor = _executor(args.executor)
    executor.add_node(node)
    try:
        return _serve(args, node, executor, side)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


class RawPingPong:
    """
    The raw ping-pong, two plain rclpy processes on a domain of their own.

    :meth:`burst` measures the round trip rate for some seconds and returns it, so
    raw bursts can alternate with the node set in the same run.
    """

    def __init__(self, phase, executor='single', qos='lockstep'):
        base = _CHILD + ['--executor', executor, '--qos', qos]
        self.phase = phase
        phase.start(base + ['--role', 'echo'], 'echo')
        self.drive = phase.start(base + ['--role', 'drive', '--commands', '--warmup', 0.2],
                                 'drive', stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE).popen
        self.bursts = []
        self.last = {}

    def burst(self, seconds, record=True):
        """Measure for ``seconds``; return round trips per second."""
        self.drive.stdin.write(f'run {seconds}\n')
        self.drive.stdin.flush()
        line = self.drive.stdout.readline()  # the drive gives up after 60 s itself
        result = last_json(line)
        if 'round_trip_hz' not in result:
            raise RuntimeError(f'the raw ping-pong failed: {line!r}{self.phase.logs()}')
        if record:
            self.bursts.append((result['round_trips'], result['seconds']))
        self.last = result
        return result['round_trip_hz']

    def rate(self, bursts=None):
        """Round trips per second over the recorded bursts (or the given ones)."""
        bursts = self.bursts if bursts is None else bursts
        return sum(n for n, _ in bursts) / sum(s for _, s in bursts)


def raw_round_trip(seconds, executor='single', qos='lockstep'):
    """Measure the round trips per second of a plain rclpy ping-pong of two processes."""
    with RosPhase('raw') as phase:
        raw = RawPingPong(phase, executor, qos)
        raw.burst(0.5, record=False)
        raw.burst(seconds)
        return raw.last


def raw_periodic(rate, seconds, priority, delay=1):
    """
    Measure the floor of the realtime loop: plain rclpy, periodic, same QoS and scheduling.

    A ``drive`` process publishes sample k on absolute deadlines at ``rate`` (like
    the plant: sleep, take the newest answer, publish), an ``echo`` process
    answers from a plain executor callback. Returns the fraction of samples whose
    answer was not back by the next deadline (``late_fraction``) and of wake-ups
    more than half a period late (``overrun_fraction``); the answer to sample k is
    due by deadline k + ``delay`` (the loop delay d of the plant).
    """
    base = _CHILD + ['--qos', 'realtime', '--priority', str(priority), '--delay', str(delay)]
    with RosPhase('raw_periodic') as phase:
        phase.start(base + ['--role', 'echo'], 'echo')
        drive = phase.start(base + ['--role', 'drive', '--rate', rate, '--seconds', seconds,
                                    '--warmup', 1.0], 'drive', stdout=subprocess.PIPE)
        out, _ = drive.popen.communicate(timeout=seconds + 120.0)
        result = last_json(out)
        if 'late_fraction' not in result:
            raise RuntimeError(f'the periodic raw ping-pong failed: {out!r}{phase.logs()}')
        return result
