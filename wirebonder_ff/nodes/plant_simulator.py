"""
plant_simulator: the simulated x-stage, publishing its encoder at the servo rate.

Wraps :class:`wirebonder_ff.core.plant.HammersteinPlant`. Topics (relative names):
``encoder`` (sensor_msgs/JointState, position[0] = y_k [m], header.stamp = t_k,
effort[0] = the command applied from t_k-1 to t_k [A], as a drive reports its current)
out, ``current_command`` (sensor_msgs/JointState, effort[0] = u_k [A], stamp = the
t_k it answers, effort[1:] = the commands for the samples after it should theirs be
late: the controller's ``servo.continuation_samples``) in, ``clock``
(rosgraph_msgs/Clock, simulated time, lockstep with ``publish_clock``) and
``diagnostics`` out.

The loop delay ``servo.delay_samples`` = d (both modes, equal to the controller's):
the command answering y_k is applied over [t_k+d, t_k+d+1]
(:class:`~wirebonder_ff.core.trials.CommandDelay`), so both modes run the same
discrete loop, the one of the offline core.

Modes (parameter ``mode``, fixed at start):

- ``lockstep``: publish y_k, wait for the command stamped t_k, integrate to k + 1
  with the command of d samples before, publish y_k+1. Deterministic: the same
  seed gives the same trials. While no command comes, y_k is republished every
  ``heartbeat`` seconds (same stamp, same value) so a late joiner or a lost
  message cannot stall the loop.
- ``realtime``: a loop on absolute deadlines of a monotonic clock (``next +=
  Ts``, never a drifting timer). At the deadline t_k+1 it integrates the interval
  that ended and picks the command for the next one by its stamp: u_w, w = k + 1
  - d, the answer to the sample published d periods before (the command answering
  y_k has until t_k+d to arrive; d = 0 is refused). A command that has not
  arrived by then makes the sample late, and the newest command that did arrive
  (an answer to an older sample, u_j) is continued: its ``effort[w - j]`` (the
  controller's feedback term held, the trial's feedforward followed), the last one
  sent ahead beyond them, u_j itself when none were sent. The loop sleeps until
  the deadline, then takes the commands directly from the subscription on the main thread (no
  executor wake-up per sample, no second Python thread competing for the
  interpreter), and runs the executor for services and timers in between. A
  sample counts as missed when it was late or the loop woke more than half a
  period after its deadline. When the oldest sample not yet answered by any
  command was published more than ``command_timeout`` ago, the amplifier is
  off: no current, and its dynamic brake (``brake_damping``) stops the stage,
  until commands come again. (The wait counts from the publication, so a stall
  of the plant's own loop, which leaves the controller nothing to answer, does
  not engage the brake when the loop catches up.) The process runs under SCHED_FIFO
  (``realtime_priority``) where the kernel allows it.
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from .executors import realtime_scheduling, run_node, take_with_info
from .messages import ns_to_stamp, publish_status, servo_qos, stamp_to_ns
from .parameters import check_overrides, declare_from_table, ParameterGuard
from ..core.config import check_loop_delay, Config
from ..core.loop_statistics import LoopStatistics
from ..core.parameter_table import MAX_CONTINUATION, node_defaults
from ..core.plant import HammersteinPlant
from ..core.trials import CommandDelay
from ..processes import PLANT_SIMULATOR

__all__ = ['PlantSimulatorNode', 'main']

_PUBLISHED_RING = 256  # publication times kept (realtime command timeout) [samples]


class PlantSimulatorNode(Node):
    """The plant simulator node (see the module docstring)."""

    def __init__(self, name=PLANT_SIMULATOR, **kwargs):
        super().__init__(name, **kwargs)
        # Parameters.
        self.values = declare_from_table(self, 'plant_simulator')
        check_overrides(self, 'plant_simulator')
        check_loop_delay(self.values, 'plant_simulator')
        ParameterGuard(self, 'plant_simulator', self.values)
        params = Config({'plant_simulator': self.values,
                         'controller': node_defaults('controller')}).plant
        self.mode = self.values['mode']
        self.plant = HammersteinPlant(params)
        self.period_ns = int(round(1e9 / params.servo_rate_hz))
        self.period = self.period_ns * 1e-9
        # Counters.
        self.stale_commands = 0
        self.late_samples = 0
        self.overruns = 0
        self.missed = 0
        self.command_timeouts = 0
        self._timed_out = None
        self._published_at = np.full(_PUBLISHED_RING, -math.inf)  # monotonic [s], by k % ring
        self.nonfinite_commands = 0
        self.foreign_commands = 0  # realtime: stamps that answer none of our recent samples
        self.command_publishers = 0
        self.stats = LoopStatistics()
        self._applied = 0.0  # command applied over the last sample interval [A]
        d = self.values['servo.delay_samples']
        self.delay_samples = d
        # Realtime picks the command for the next interval by its stamp (it answers the
        # sample d - 1 before the last one): one sample of the delay is the wall clock's.
        self._delay = CommandDelay(d if self.mode == 'lockstep' else 1)
        self._held = 0.0  # realtime: the command picked at the last deadline [A]
        # Realtime: commands received, by stamp index k % ring (u, k, reception wall ns).
        self._ring_u = np.zeros(_PUBLISHED_RING)
        self._ring_k = np.full(_PUBLISHED_RING, -1, dtype=np.int64)
        self._ring_wall = np.zeros(_PUBLISHED_RING, dtype=np.int64)
        # ... and the commands sent ahead with each (effort[1:]), how many of them.
        self._ring_c = np.zeros((_PUBLISHED_RING, MAX_CONTINUATION))
        self._ring_m = np.zeros(_PUBLISHED_RING, dtype=np.int64)
        self.continued_samples = 0  # late samples given a command sent ahead
        self._published_wall = np.zeros(_PUBLISHED_RING, dtype=np.int64)
        self._newest_k = -1  # stamp index of the newest command received
        # Publishers / subscriptions.
        servo = MutuallyExclusiveCallbackGroup()
        qos = servo_qos(self.mode)
        self.encoder_pub = self.create_publisher(JointState, 'encoder', qos)
        self.clock_pub = self.create_publisher(Clock, 'clock', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        self._command_sub = self.create_subscription(JointState, 'current_command',
                                                     self._on_command, qos, callback_group=servo)
        self._encoder = JointState()
        self._encoder.name = ['x']
        self._clock_msg = Clock()
        self.create_timer(self.values['diagnostics_period'], self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        if self.mode == 'lockstep':
            self.create_timer(self.values['heartbeat'], self._heartbeat, callback_group=servo)
            self._last_publish = time.monotonic()
            self._publish_sample()
        else:
            self._next_deadline = None
            self.poll = self._realtime_poll  # run_nodes serves it with poll_loop
            self.poll_subscriptions = []  # commands are only needed at the deadline
            self.poll_deadline = lambda: self._next_deadline
            self.poll_period = self.period  # poll_loop sizes the executor's slot by it
        self.scheduling = (realtime_scheduling(self, self.values['realtime_priority'])
                           if self.mode == 'realtime' else 'SCHED_OTHER (lockstep)')
        self.get_logger().info(
            f'plant_simulator ready: mode {self.mode}, {params.servo_rate_hz:g} Hz, '
            f'm {params.mass:g} kg, Kf {params.motor_constant:g} N/A, '
            f'i_max {params.i_max:g} A, noise {params.noise_std:g} m, seed {params.seed}')

    # -- publishing -----------------------------------------------------------------
    def _publish_sample(self):
        t_ns = self.plant.sample * self.period_ns
        msg = self._encoder
        ns_to_stamp(msg.header.stamp, t_ns)
        msg.position = [self.plant.measurement]
        msg.effort = [self._applied]  # the current applied over the last interval
        self.encoder_pub.publish(msg)
        i = self.plant.sample % _PUBLISHED_RING
        self._published_wall[i] = time.time_ns()
        self._published_at[i] = time.monotonic()
        if self.mode == 'lockstep' and self.values['publish_clock']:
            ns_to_stamp(self._clock_msg.clock, t_ns)
            self.clock_pub.publish(self._clock_msg)

    def _command_value(self, msg):
        u = msg.effort[0] if len(msg.effort) else math.nan
        if not math.isfinite(u):
            self.nonfinite_commands += 1
            u = 0.0
        return u

    # -- lockstep -------------------------------------------------------------------
    def _on_command(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.mode == 'realtime':  # the executor took it between deadlines: keep it
            self._keep(t_ns, msg, time.time_ns())
            return
        expected = self.plant.sample * self.period_ns
        if t_ns != expected:
            self.stale_commands += 1  # a duplicate or an answer to an old sample
            return
        self._applied = self._delay.push(self._command_value(msg))
        self.plant.advance(self._applied)
        self.stats.tick(time.monotonic())
        self._last_publish = time.monotonic()
        self._publish_sample()

    def _heartbeat(self):
        if time.monotonic() - self._last_publish >= 0.5 * self.values['heartbeat']:
            self._last_publish = time.monotonic()
            self._publish_sample()

    # -- realtime -------------------------------------------------------------------
    def _realtime_poll(self):
        """
        Serve the realtime loop: take commands, run the sample that is due.

        Called in a tight loop by :func:`.common.poll_loop`; returns True when it
        did work. Deadlines are absolute (``next += Ts`` on the monotonic clock).
        """
        now = time.monotonic()
        if self._next_deadline is None:
            self._next_deadline = now + self.period
            self._publish_sample()
            return True
        if now < self._next_deadline:
            return False
        got = take_with_info(self._command_sub)
        while got is not None:  # the commands that came since the last deadline
            msg, info = got
            self._keep(stamp_to_ns(msg.header.stamp), msg, info['received_timestamp'])
            got = take_with_info(self._command_sub)
        period = self.period
        deadline = self._next_deadline
        self.stats.tick(now)
        overrun = now - deadline > 0.5 * period
        self.overruns += overrun
        # The next interval applies u_w, w = s + 1 - d: it answers y_w, published d
        # periods ago. Missing (late): the newest command before it is held.
        w = self.plant.sample + 1 - self.delay_samples
        k = self._newest_before(w)
        late = k != w
        braked = False
        if k >= 0:
            i = k % _PUBLISHED_RING
            m = int(self._ring_m[i])
            if late and m:  # the newest command's continuation: feedback held, f followed
                self._held = float(self._ring_c[i, min(w - k, m) - 1])
                self.continued_samples += 1
            else:
                self._held = float(self._ring_u[i])
            if not late:  # from publishing y_w to receiving u_w, on the system clock
                self.stats.latency((int(self._ring_wall[i]) -
                                    int(self._published_wall[i])) * 1e-9)
        if late and self._newest_k >= 0:
            if now - self._waiting_since(self._newest_k) > self.values['command_timeout']:
                braked = True  # the controller is gone: amplifier off, dynamic brake
                self._held = 0.0
                if not self.command_timeouts or self._timed_out != self._newest_k:
                    self.get_logger().error('no command for more than command_timeout: '
                                            'current off, dynamic brake on')
                self.command_timeouts += 1
                self._timed_out = self._newest_k
        self.late_samples += late
        self.missed += late or overrun
        self._applied = 0.0 if braked else self._delay.push(self._held)
        self.plant.advance(self._applied, braked)
        self._publish_sample()
        self._next_deadline = deadline + period
        if now - self._next_deadline > 10 * period:  # far behind: resynchronise
            self._next_deadline = now + period
        return True

    def _keep(self, t_ns, msg, received_wall_ns):
        """
        Keep a received command by its stamp (realtime); foreign stamps are counted.

        ``effort[0]`` is u_k, ``effort[1:]`` (up to ``MAX_CONTINUATION``) the
        commands for the samples after it should their own be late; a
        continuation with a non-finite value is dropped (and counted).
        """
        if not self._ours(t_ns):
            return
        k = t_ns // self.period_ns
        i = k % _PUBLISHED_RING
        u = self._command_value(msg)
        m = min(len(msg.effort) - 1, MAX_CONTINUATION)
        if m > 0:
            row = self._ring_c[i]
            row[:m] = msg.effort[1:m + 1]
            if not np.all(np.isfinite(row[:m])):
                self.nonfinite_commands += 1
                m = 0
        self._ring_m[i] = max(m, 0)
        self._ring_u[i], self._ring_k[i], self._ring_wall[i] = u, k, received_wall_ns
        if k > self._newest_k:
            self._newest_k = k

    def _newest_before(self, w):
        """Return the newest stamp index <= ``w`` received in the ring (-1: none)."""
        ring_k = self._ring_k
        # Nothing newer than the newest came: usually one look (w itself, or the newest).
        for k in range(min(w, self._newest_k), max(w - 100, -1), -1):
            if ring_k[k % _PUBLISHED_RING] == k:
                return k
        return -1

    def _waiting_since(self, answered):
        """
        Return when the oldest sample after the answered one was published [s, monotonic].

        ``answered`` is the stamp index the newest command answers; a sample
        older than the ring of publication times counts as published long ago,
        none (every published sample answered) as never.
        """
        k = answered + 1
        if k > self.plant.sample:  # every published sample is answered
            return math.inf
        if self.plant.sample - k >= _PUBLISHED_RING:
            return -math.inf
        return float(self._published_at[k % _PUBLISHED_RING])

    def _ours(self, t_ns):
        """
        Tell whether a command answers one of the last 100 samples (realtime).

        A command stamped otherwise (another publisher on ``current_command``: a
        test tool, a replayed bag) is counted and never applied.
        """
        back = self.plant.sample * self.period_ns - t_ns
        if 0 <= back <= 100 * self.period_ns and back % self.period_ns == 0:
            return True
        self.foreign_commands += 1
        return False

    # -- diagnostics ----------------------------------------------------------------
    def _publish_diagnostics(self):
        s = self.stats.summary(self.period)
        samples = max(self.plant.sample, 1)
        level = DiagnosticStatus.OK
        message = 'ok'
        if self.mode == 'realtime' and self.missed / samples > 0.005:
            level, message = DiagnosticStatus.WARN, 'more than 0.5 % late or missed samples'
        if self.plant.nonfinite_commands or self.nonfinite_commands:
            level, message = DiagnosticStatus.WARN, 'non-finite commands treated as zero'
        self.command_publishers = self.count_publishers(self._command_sub.topic_name)
        if self.command_publishers > 1:
            level = DiagnosticStatus.ERROR
            message = (f'servo topic fault: {self.command_publishers} publishers on '
                       'current_command (1 allowed)')
        values = dict(mode=self.mode, scheduling=self.scheduling, sample=self.plant.sample,
                      late_samples=self.late_samples, deadline_misses=self.overruns,
                      missed_samples=self.missed, miss_fraction=self.missed / samples,
                      command_timeouts=self.command_timeouts,
                      continued_samples=self.continued_samples,
                      stale_commands=self.stale_commands,
                      nonfinite_commands=self.nonfinite_commands,
                      command_publishers=self.command_publishers,
                      foreign_commands=self.foreign_commands, **s)
        publish_status(self, self.diag_pub, 'servo loop', level, message, values)

    def close(self):
        """Stop the realtime loop."""
        self.poll = None


def main(args=None):
    """Run the plant simulator node."""
    return run_node(PlantSimulatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
