"""
The lockstep loop benchmark: the node set's samples per second against the raw round trip.

The raw ping-pong (:class:`~wirebonder_ff.benchmarks.pingpong.RawPingPong`) stays up
for the whole run; for every node-set variant, bursts of raw round trips alternate
with trials of the node set (:class:`LockstepNodeSet`) in rounds of about 2 s, so
both see the same machine load.
"""

import statistics
import time

from .common import cpu_cores, DEFAULT_CONFIG, machine, progress, RosPhase
from .pingpong import RawPingPong
from ..processes import (command, CONTROLLER, ILC_LEARNER, NODE_NAMES, PLANT_SIMULATOR,
                         write_params_file)

__all__ = ['LockstepNodeSet', 'bench_lockstep']


class LockstepNodeSet:
    """The node set in lockstep mode; :meth:`run_for` runs trials and counts samples."""

    def __init__(self, phase, executables, config_path, monitoring):
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from ..nodes.messages import record_from_message, record_qos

        self.phase = phase
        self.label = '+'.join(executables)
        overrides = {PLANT_SIMULATOR: {'mode': 'lockstep'},
                     CONTROLLER: {'mode': 'lockstep', 'monitoring.publish': bool(monitoring)},
                     ILC_LEARNER: {'state_dir': str(phase.log_dir / 'state')}}
        params = write_params_file(phase.log_dir / 'params.yaml', config_path, overrides,
                                   nodes=NODE_NAMES, validate=True)
        for exe in executables:
            phase.start(command(exe, params, fallback=True), exe)
        node = phase.start_ros()
        self.records = {}

        def on_record(msg):
            rec = record_from_message(msg)
            self.records[rec.meta.get('trial_id')] = rec

        node.create_subscription(Float64MultiArray, 'trial/record', on_record, record_qos())
        self._trigger = Trigger
        self.start = node.create_client(Trigger, f'{CONTROLLER}/start_trial')
        phase.spin_until(self.start.service_is_ready, 60.0,
                         f'{self.label}: controller/start_trial')
        self.trials = []

    def trial(self):
        """Run one trial; return ``(samples, wall_seconds)`` as the controller measured."""
        import yaml

        future = self.start.call_async(self._trigger.Request())
        self.phase.spin_until(future.done, 30.0, f'{self.label}: start_trial')
        resp = future.result()
        info = yaml.safe_load(resp.message) if resp.message else {}
        if not resp.success:
            raise RuntimeError(f'{self.label}: start_trial refused: {info}')
        tid = info['trial_id']
        self.phase.spin_until(lambda: tid in self.records, 60.0 + 10.0 * info['duration_s'],
                              f'{self.label}: trial {tid} record')
        rec = self.records.pop(tid)
        return int(rec.meta['samples']), float(rec.meta['wall_seconds'])

    def run_for(self, seconds):
        """Run trials until their wall time adds up to ``seconds``; return the rate."""
        done = []
        while not done or sum(w for _, w in done) < seconds:
            done.append(self.trial())
        self.trials.extend(done)
        return sum(n for n, _ in done) / sum(w for _, w in done)


def _timed(procs, work, into):
    """Run ``work()``; add the CPU cores of ``procs`` meanwhile to ``into``; return its value."""
    cpu0, t0 = procs.cpu_seconds(), time.monotonic()
    value = work()
    for name, cores in cpu_cores(cpu0, procs.cpu_seconds(), time.monotonic() - t0).items():
        into.setdefault(name, []).append(cores)
    return value


def _measure_variant(raw_phase, raw, executables, config_path, monitoring, rounds, chunk):
    """Alternate raw bursts and node-set trials for one variant; return its figures."""
    with RosPhase('lockstep') as phase:
        nodes = LockstepNodeSet(phase, executables, config_path, monitoring)
        nodes.trial()  # warm-up, not counted
        first = len(raw.bursts)
        cpu, raw_cpu = {}, {}
        for i in range(rounds):
            raw_hz = _timed(raw_phase.procs, lambda: raw.burst(chunk), raw_cpu)
            loop_hz = _timed(phase.procs, lambda: nodes.run_for(chunk), cpu)
            progress(f'loop lockstep:   round {i + 1}: raw {raw_hz:.1f} Hz, loop '
                     f'{loop_hz:.1f} Hz ({loop_hz / raw_hz:.3f})')
    samples = sum(n for n, _ in nodes.trials)
    wall = sum(w for _, w in nodes.trials)
    loop_hz = samples / wall
    raw_hz = raw.rate(raw.bursts[first:])
    progress(f'loop lockstep: {loop_hz:.1f} samples/s over {len(nodes.trials)} trials '
             f'({samples} samples in {wall:.2f} s), raw beside it {raw_hz:.1f} Hz, '
             f'ratio {loop_hz / raw_hz:.3f}')
    return {'loop_hz': loop_hz, 'raw_round_trip_hz': raw_hz, 'ratio': loop_hz / raw_hz,
            'trials': len(nodes.trials),
            'process_cpu_cores': {name: round(statistics.mean(v), 3)
                                  for name, v in cpu.items()},
            'raw_rtt_us_p99': raw.last.get('rtt_us_p99'),
            'raw_process_cpu_cores': {name: round(statistics.mean(v), 3)
                                      for name, v in raw_cpu.items()}}


def bench_lockstep(seconds, bringup=False, monitoring='both', config_path=DEFAULT_CONFIG):
    """
    Measure the lockstep loop through topics against the raw rclpy round trip.

    The raw ping-pong (two plain rclpy processes, JointState both ways, the QoS of
    ``servo_qos('lockstep')``, single-threaded executors) stays up for the whole run;
    a variant's ratio is its samples per second over the raw rate of the bursts
    interleaved with it.

    Parameters
    ----------
    seconds : float
        Measured time of each variant, and of the raw bursts beside it [s].
    bringup : bool
        Also measure the one-process ``bringup``.
    monitoring : {'on', 'off', 'both'}
        ``monitoring.publish`` settings of the controller to measure; ``loop_hz`` is
        the first of them (``on``, the default configuration, for ``both``).
    config_path : str or pathlib.Path
        Configuration (task, gains, plant).

    Returns
    -------
    dict
        The figures.

    """
    settings = {'on': [True], 'off': [False], 'both': [True, False]}[monitoring]
    rounds = max(2, int(round(seconds / 2.0)))
    chunk = seconds / rounds
    out = {'benchmark': 'loop', 'mode': 'lockstep', 'seconds': float(seconds),
           'rounds': rounds, 'monitoring': settings[0]}
    variants = [('', NODE_NAMES, mon) for mon in settings]
    if bringup:
        variants += [('bringup_', ('bringup',), mon) for mon in settings]
    with RosPhase('raw') as raw_phase:
        raw = RawPingPong(raw_phase)
        progress('loop lockstep: raw rclpy ping-pong up (2 processes, JointState, lockstep '
                 f'QoS, single-threaded executors): {raw.burst(0.5, record=False):.1f} Hz')
        for prefix, exes, mon in variants:
            suffix = '' if mon == settings[0] else f'_monitoring_{"on" if mon else "off"}'
            progress(f'loop lockstep: {" + ".join(exes)}, monitoring.publish '
                     f'{str(mon).lower()}: {rounds} rounds of {chunk:.3g} s raw, '
                     f'{chunk:.3g} s of trials')
            figures = _measure_variant(raw_phase, raw, exes, config_path, mon, rounds, chunk)
            out.update({f'{prefix}{key}{suffix}': value for key, value in figures.items()})
    out['raw_round_trip_hz_all'] = raw.rate()
    out.update(machine())
    progress(f'loop lockstep: ratio {out["ratio"]:.3f} (loop {out["loop_hz"]:.1f} Hz / raw '
             f'{out["raw_round_trip_hz"]:.1f} Hz; target >= 0.7)')
    return out
