"""
The realtime loop benchmark: deadline misses and jitter of the node set at a servo rate.

Plant, controller and learner run in realtime mode; the window's figures are
differences of two snapshots of the plant's ``diagnostics`` (so start-up is
excluded). The controller regulates, or runs trials back to back
(:class:`TrialChain`). The raw ping-pong with the realtime QoS and the periodic
plain-rclpy floor (:func:`~wirebonder_ff.benchmarks.pingpong.raw_periodic`) are
measured in the same run for comparison.
"""

import math
import time

from .common import cpu_cores, DEFAULT_CONFIG, machine, progress, RosPhase
from .pingpong import raw_periodic, raw_round_trip
from ..processes import (command, CONTROLLER, ILC_LEARNER, NODE_NAMES, PLANT_SIMULATOR,
                         write_params_file)

__all__ = ['TrialChain', 'bench_realtime']


def _diagnostics_of(msg, prefix):
    """Return the key/values of the status whose name starts with ``prefix``, or None."""
    for status in msg.status:
        if status.name.startswith(prefix):
            values = {}
            for kv in status.values:
                try:
                    values[kv.key] = float(kv.value)
                except ValueError:
                    values[kv.key] = kv.value
            values['_received'] = time.monotonic()
            return values
    return None


class TrialChain:
    """
    Trials one after the other: the next starts when the record of the last is back.

    :meth:`step` is called from the spin loop and never blocks, so the calls
    themselves do not load the controller. A refused ``start_trial`` is asked again
    after 0.1 s. The records are only subscribed to with ``records``.
    """

    def __init__(self, node, records=True):
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from ..nodes.messages import record_from_message, record_qos

        self._request = Trigger.Request
        self._decode = record_from_message
        self.client = node.create_client(Trigger, f'{CONTROLLER}/start_trial')
        self.future = self.running = None
        self.retry = 0.0
        self.started = self.done = 0
        self.records = {}
        if records:
            node.create_subscription(Float64MultiArray, 'trial/record', self._on_record,
                                     record_qos())

    def _on_record(self, msg):
        meta = self._decode(msg).meta
        self.records[meta.get('trial_id')] = meta

    def step(self):
        """Advance: take the answer of a call, see the running trial end, call again."""
        import yaml

        if self.future is not None:
            if not self.future.done():
                return
            resp = self.future.result()
            self.future = None
            if resp.success:
                self.running = yaml.safe_load(resp.message)['trial_id']
                self.started += 1
            else:
                self.retry = time.monotonic() + 0.1
        if self.running is not None:
            if self.running not in self.records:
                return
            self.running = None
            self.done += 1
        if time.monotonic() >= self.retry:
            self.future = self.client.call_async(self._request())


def _floors(rate, seconds, config_path):
    """Measure the raw round trip and the periodic plain-rclpy floor; return both."""
    from ..core.config import load_config

    raw_seconds = min(float(seconds), 5.0)
    progress(f'loop realtime: raw rclpy ping-pong with the realtime QoS (best effort, '
             f'depth 1), {raw_seconds:g} s, for the round-trip times plain rclpy gets here')
    raw = raw_round_trip(raw_seconds, qos='realtime')
    rtt = [raw.get(f'rtt_us_{q}', math.nan) for q in ('p50', 'p99', 'max')]
    progress(f'loop realtime: raw round trip {raw["round_trip_hz"]:.1f} Hz, RTT p50 '
             f'{rtt[0]:.0f} us, p99 {rtt[1]:.0f} us, max {rtt[2]:.0f} us (period '
             f'{1e6 / rate:.0f} us)')
    plant = load_config(config_path)['plant_simulator']
    priority, delay = plant['realtime_priority'], plant['servo.delay_samples']
    floor = raw_periodic(rate, raw_seconds, priority, delay)
    progress(f'loop realtime: floor, plain rclpy periodic at {rate:g} Hz with the same QoS, '
             f'scheduling (SCHED_FIFO {priority}, 0 = off) and loop delay (answer due '
             f'{delay} period(s) later), {raw_seconds:g} s: '
             f'{floor["miss_fraction"]:.4f} missed ({floor["late_fraction"]:.4f} late, '
             f'{floor["overrun_fraction"]:.4f} overruns)')
    return raw, floor


def _window(phase, rate, seconds, trials, config_path, warmup):
    """Start the node set, wait out the warm-up, measure the window; return snapshots."""
    from diagnostic_msgs.msg import DiagnosticArray

    from ..core.config import load_config

    period = load_config(config_path)['plant_simulator']['diagnostics_period']
    overrides = {PLANT_SIMULATOR: {'mode': 'realtime', 'servo_rate_hz': float(rate)},
                 CONTROLLER: {'mode': 'realtime', 'servo_rate_hz': float(rate)},
                 ILC_LEARNER: {'state_dir': str(phase.log_dir / 'state')}}
    params = write_params_file(phase.log_dir / 'params.yaml', config_path, overrides,
                               nodes=NODE_NAMES, validate=True)
    progress(f'loop realtime: {", ".join(NODE_NAMES)} at {rate:g} Hz, {seconds:g} s window'
             f'{" with trials" if trials else " (controller regulating)"}')
    for exe in NODE_NAMES:
        phase.start(command(exe, params, fallback=True), exe)
    node = phase.start_ros()
    latest = {}

    def on_diag(msg):
        for key, prefix in (('plant', PLANT_SIMULATOR), ('controller', CONTROLLER)):
            values = _diagnostics_of(msg, prefix)
            if values is not None:
                latest[key] = values

    node.create_subscription(DiagnosticArray, 'diagnostics', on_diag, 10)
    chain = TrialChain(node, records=trials)
    phase.spin_until(chain.client.service_is_ready, 60.0, 'controller/start_trial')
    t_up = time.monotonic()
    phase.spin_until(lambda: time.monotonic() - t_up >= warmup and 'plant' in latest
                     and latest['plant']['_received'] > t_up + warmup, warmup + 30.0,
                     'plant diagnostics')
    first = latest['plant']
    cpu0 = phase.procs.cpu_seconds()
    progress(f'loop realtime: window starts at plant sample {first["sample"]:.0f}')

    def window_done():
        if trials:
            chain.step()
        return latest['plant']['_received'] - first['_received'] >= seconds - 0.25 * period

    phase.spin_until(window_done, seconds + 30.0, 'plant diagnostics')
    last = latest['plant']
    cpu = cpu_cores(cpu0, phase.procs.cpu_seconds(), last['_received'] - first['_received'])
    return first, last, latest.get('controller', {}), cpu, chain


def _figures(rate, seconds, first, last, ctrl, cpu, chain):
    """Return the window's figures from the two plant snapshots."""
    samples = int(last['sample'] - first['sample'])
    late = int(last['late_samples'] - first['late_samples'])
    overruns = int(last['deadline_misses'] - first['deadline_misses'])
    # missed_samples counts a sample once when it is late and overran; a plant
    # without it gives late + overruns (a sample may count twice).
    if 'missed_samples' in last and 'missed_samples' in first:
        missed = int(last['missed_samples'] - first['missed_samples'])
    else:
        missed = late + overruns
    span = last['_received'] - first['_received']
    records = chain.records
    return {'benchmark': 'loop', 'mode': 'realtime', 'rate_hz': float(rate),
            'seconds': float(seconds), 'samples': samples, 'window_seconds': span,
            'late_samples': late, 'deadline_misses': overruns, 'missed_samples': missed,
            'deadline_miss_fraction': missed / max(samples, 1),
            'late_fraction': late / max(samples, 1),
            'overrun_fraction': overruns / max(samples, 1),
            # deadlines the plant skips when it resynchronises are in no count
            'skipped_deadlines': max(int(round(span * rate)) - samples, 0),
            'period_jitter_us_p50': last.get('jitter_us_p50'),
            'period_jitter_us_p99': last.get('jitter_us_p99'),
            'period_jitter_us_max': last.get('jitter_us_max'),
            'latency_us_p99': last.get('latency_us_p99'),
            'jitter_window_samples': int(min(last['sample'], 8192)),
            'plant_rate_hz': last.get('rate_hz'), 'controller_rate_hz': ctrl.get('rate_hz'),
            'controller_jitter_us_p99': ctrl.get('jitter_us_p99'),
            'trials_started': chain.started, 'trials_done': chain.done,
            'trials_aborted': sum(bool(m.get('aborted')) for m in records.values()),
            'trial_lost_samples': sum(int(m.get('lost', 0)) for m in records.values()),
            'process_cpu_cores': cpu}


def bench_realtime(rate, seconds, trials=False, config_path=DEFAULT_CONFIG, warmup=2.0):
    """
    Measure deadline misses and jitter of the realtime loop (plant, controller, learner).

    Parameters
    ----------
    rate : float
        Servo rate of plant and controller [Hz].
    seconds : float
        Measured window [s].
    trials : bool
        Run trials back to back during the window (else the controller regulates).
    config_path : str or pathlib.Path
        Configuration.
    warmup : float
        Time after the controller is up before the window starts [s].

    Returns
    -------
    dict
        The figures.

    """
    raw, floor = _floors(rate, seconds, config_path)
    with RosPhase('realtime') as phase:
        first, last, ctrl, cpu, chain = _window(phase, rate, seconds, trials, config_path,
                                                warmup)
    out = _figures(rate, seconds, first, last, ctrl, cpu, chain)
    out.update({'raw_round_trip_hz': raw['round_trip_hz'],
                'raw_rtt_us_p50': raw.get('rtt_us_p50'), 'raw_rtt_us_p99': raw.get('rtt_us_p99'),
                'raw_rtt_us_max': raw.get('rtt_us_max'),
                'scheduling': last.get('scheduling'),
                'floor_late_fraction': floor['late_fraction'],
                'floor_overrun_fraction': floor['overrun_fraction'],
                'floor_miss_fraction': floor['miss_fraction']})
    out.update(machine())
    progress(f'loop realtime: {out["samples"]} samples, {out["missed_samples"]} missed '
             f'({out["late_samples"]} late, {out["deadline_misses"]} overruns): '
             f'{out["deadline_miss_fraction"]:.5f} (target <= 0.005), '
             f'{out["trials_done"]} trials; period jitter p50 '
             f'{out["period_jitter_us_p50"]} us, p99 {out["period_jitter_us_p99"]} us, max '
             f'{out["period_jitter_us_max"]} us; latency p99 {out["latency_us_p99"]} us')
    return out
