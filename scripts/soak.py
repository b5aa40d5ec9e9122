#!/usr/bin/env python3
"""
Soak run: many consecutive trials through the node set, resident memory per node.

Starts plant_simulator, controller and ilc_learner from the install tree (lockstep, on a
private ROS domain, discovery on loopback, the learner's state in a temporary folder),
runs ``--trials`` consecutive trials, as ``/controller/start_trial`` calls and
``/ilc_learner/run_ilc`` calls of ``--ilc-trials`` trials each (four start_trial calls,
then one run_ilc, and so on), and samples the resident set size (psutil) of every node
process after the warm-up (``--warmup`` trials) and at the end. Progress goes to stdout;
the last line is one JSON object::

    {"trials": 200, "warmup_trials": 12, "seconds": ..., "task": {...},
     "start_trial_calls": ..., "run_ilc_calls": ...,
     "nodes": {"plant_simulator": {"pid": ..., "rss_start_mb": ..., "rss_end_mb": ...,
                                   "rss_max_mb": ..., "growth_fraction": ...}, ...}}

The processes are ended by their pid (process group) when the run ends, fails, or is
interrupted (Ctrl-C, SIGTERM). Run it with the venv's interpreter from the repository
root, after ``bash scripts/setup.sh``::

    .venv/bin/python scripts/soak.py                 # default config, task: first move
    .venv/bin/python scripts/soak.py --moves 0       # the whole default task (slow)

``--mode realtime`` runs plant and controller in realtime (``--rate`` Hz; at 1000 Hz with
feedback designed for 1 kHz as test/test_nodes_realtime.py does) and only run_ilc calls
(learning between all trials; a failed call is counted, not fatal). ``--stress N``
starts N busy-looping processes beside the node set (ended by pid). The summary then
also has the commands seen on ``current_command`` (count, largest |u|, non-finite, the
longest gap between two [s]), the plant's command timeouts (brake engagements) and the
trials learned from / not learned from::

    .venv/bin/python scripts/soak.py --mode realtime --trials 100 --ilc-trials 5
    .venv/bin/python scripts/soak.py --mode realtime --trials 5 --ilc-trials 5 --stress 2
"""

import argparse
import json
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from wirebonder_ff.processes import (command, DEFAULT_CONFIG, executable, NODE_NAMES,
                                     ProcessGroup, ros_context, write_params_file)

NODES = NODE_NAMES


def parse_args(argv=None):
    """Parse the command line."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', type=Path, default=DEFAULT_CONFIG,
                        help='node-set configuration (node: ros__parameters: form)')
    parser.add_argument('--trials', type=int, default=200, help='trials in all')
    parser.add_argument('--logs', type=Path, default=None,
                        help='keep the node logs in this folder (default: a temporary one)')
    parser.add_argument('--warmup', type=int, default=10,
                        help='trials before the first memory sample (rounded up to a '
                        'whole call)')
    parser.add_argument('--ilc-trials', type=int, default=4, help='trials per run_ilc call')
    parser.add_argument('--moves', type=int, default=1,
                        help='keep the first N moves of the configured task (0: all)')
    parser.add_argument('--settle', type=float, default=0.05,
                        help='task.settle [s] (negative: as configured)')
    parser.add_argument('--progress-every', type=int, default=20, help='trials per line')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep',
                        help='servo mode of plant and controller')
    parser.add_argument('--rate', type=float, default=2000.0,
                        help='servo rate with --mode realtime [Hz] (1000: 1 kHz gains)')
    parser.add_argument('--delay', type=int, default=None,
                        help='servo.delay_samples of plant and controller (default: '
                        'as configured)')
    parser.add_argument('--stress', type=int, default=0,
                        help='busy-looping processes beside the node set')
    return parser.parse_args(argv)


def build_params(args, folder):
    """Write the params file: the configuration, its task shortened, state in ``folder``."""
    import yaml
    data = yaml.safe_load(args.config.read_text(encoding='utf-8')) or {}
    ctrl = dict((data.get('controller') or {}).get('ros__parameters') or {})
    overrides = {'controller': {}, 'ilc_learner': {'ilc.trials': int(args.ilc_trials),
                                                   'state_dir': str(folder / 'learner_state')}}
    if args.moves > 0:
        for key in ('task.distances', 'task.accelerations'):
            if key in ctrl:
                overrides['controller'][key] = list(ctrl[key])[:args.moves]
    if args.settle >= 0.0:
        overrides['controller']['task.settle'] = float(args.settle)
    if args.mode == 'realtime':
        overrides['plant_simulator'] = realtime_overrides(args.rate, plant=True)
        overrides['controller'].update(realtime_overrides(args.rate))
    if args.delay is not None:
        for node in ('plant_simulator', 'controller'):
            overrides.setdefault(node, {})['servo.delay_samples'] = int(args.delay)
    ctrl.update(overrides['controller'])
    task = {k: v for k, v in ctrl.items() if k.startswith('task.')}
    return write_params_file(folder / 'soak_params.yaml', data, overrides, nodes=NODES), task


def realtime_overrides(rate, plant=False):
    """Return the realtime parameters at ``rate`` Hz (feedback for 1 kHz below 2 kHz)."""
    from wirebonder_ff.core.feedback import design_pid
    out = {'mode': 'realtime', 'servo_rate_hz': float(rate), 'diagnostics_period': 0.5}
    if not plant and rate < 2000.0:
        gains = design_pid(0.9, 15.0, 30.0)  # test/test_nodes_realtime.py
        out.update({'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                    'feedback.kd': gains.kd, 'feedback.tau': gains.tau})
    return out


def busy_loops(n):
    """Start ``n`` busy-looping processes; return their Popen handles."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]


def end_processes(procs):
    """End processes started by :func:`busy_loops`, by their pid."""
    for proc in procs:
        proc.kill()
        proc.wait(timeout=5.0)


def watch_servo(client, u_max):
    """Observe current_command and the plant's diagnostics; return the running figures."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from wirebonder_ff.nodes.messages import servo_qos
    seen = {'commands': 0, 'max_abs_u': 0.0, 'nonfinite': 0, 'beyond_u_max': 0,
            'longest_gap_s': 0.0, 'plant': {}, '_last': None}

    def command(msg):
        now = time.monotonic()
        u = msg.effort[0] if len(msg.effort) else float('nan')
        seen['commands'] += 1
        if u != u or abs(u) == float('inf'):
            seen['nonfinite'] += 1
        else:
            seen['max_abs_u'] = max(seen['max_abs_u'], abs(u))
            seen['beyond_u_max'] += abs(u) > u_max
        if seen['_last'] is not None:
            seen['longest_gap_s'] = max(seen['longest_gap_s'], now - seen['_last'])
        seen['_last'] = now

    def diagnostics(msg):
        for status in msg.status:
            if status.name.startswith('plant_simulator'):
                seen['plant'] = {kv.key: kv.value for kv in status.values}

    client.node.create_subscription(JointState, 'current_command', command,
                                    servo_qos('realtime'))
    client.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics, 10)
    return seen


class SoakClient:
    """The soak's rclpy node: Trigger calls to the node set, spun in this thread."""

    def __init__(self, ros, group):
        from rcl_interfaces.srv import GetParameters
        from rclpy.executors import SingleThreadedExecutor
        from std_srvs.srv import Trigger
        self.group = group
        self.node = ros.create_node('soak_client')
        self._request = Trigger.Request
        self._triggers = {name: self.node.create_client(Trigger, name)
                          for name in ('controller/start_trial', 'ilc_learner/run_ilc')}
        self._ready = [self.node.create_client(GetParameters, f'{node}/get_parameters')
                       for node in NODES] + list(self._triggers.values())
        self.executor = SingleThreadedExecutor(context=ros.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate, timeout):
        """Spin until ``predicate()`` holds; return whether it did within ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def wait_for_nodes(self, timeout=60.0):
        """Wait until the parameter and Trigger services of the three nodes answer."""
        deadline = time.monotonic() + timeout
        for client in self._ready:
            if not self.spin_until(client.service_is_ready, deadline - time.monotonic()):
                raise RuntimeError(f'{client.srv_name} did not come up within {timeout:g} s'
                                   f'{self.logs()}')

    def trigger(self, service, timeout=60.0):
        """Call a Trigger service; return ``(success, reply parsed as YAML)``."""
        import yaml
        future = self._triggers[service].call_async(self._request())
        if not self.spin_until(future.done, timeout):
            raise RuntimeError(f'{service} did not answer within {timeout:g} s{self.logs()}')
        response = future.result()
        return response.success, (yaml.safe_load(response.message) or {})

    def logs(self):
        """Return the end of the node processes' output."""
        return self.group.logs()

    def close(self):
        """Shut the executor down (the node goes with the ROS session)."""
        self.executor.shutdown(timeout_sec=1.0)


def rss_mb(pids):
    """Return ``{node: resident set size [MB]}`` of the node processes."""
    import psutil
    return {node: psutil.Process(pid).memory_info().rss / 2 ** 20 for node, pid in pids.items()}


def decoded_records(client):
    """
    Collect trial ids from ``trial/record`` (a record that does not decode is counted).

    Also sums the records' samples and their rejected, lost and late counts.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from wirebonder_ff.nodes.messages import record_from_message
    seen = {'ids': [], 'refused': 0, 'aborted': 0,
            'samples': {'total': 0, 'rejected': 0, 'lost': 0, 'late': 0}}

    def decode(msg):
        try:
            record = record_from_message(msg)
        except ValueError:
            seen['refused'] += 1
            return
        seen['ids'].append(record.meta.get('trial_id'))
        seen['aborted'] += bool(record.meta.get('aborted'))
        counts = seen['samples']
        counts['total'] += int(record.signals.shape[1])
        for key in ('rejected', 'lost', 'late'):
            counts[key] += int(record.meta.get(key, 0))

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    client.node.create_subscription(Float64MultiArray, 'trial/record', decode, qos)
    return seen


def soak(args):
    """Run the soak; return the summary dict."""
    try:
        for exe in NODES:
            executable(exe)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    with tempfile.TemporaryDirectory(prefix='wbff_soak_') as tmp:
        params, task = build_params(args, Path(tmp))
        print(f'[soak] {args.trials} trials, task {task}, run_ilc of {args.ilc_trials} '
              f'trials after every 4 start_trial calls', flush=True)
        with ros_context(log_dir=Path(tmp) / 'ros_log') as ros, \
                ProcessGroup(ros.env, args.logs or Path(tmp) / 'logs') as group:
            procs = [group.start(command(exe, params), exe) for exe in NODES]
            client = SoakClient(ros, group)
            try:
                client.wait_for_nodes()
                pids = {node: proc.pid for node, proc in zip(NODES, procs)}
                print(f'[soak] domain {ros.domain_id}, pids {pids}', flush=True)
                records = decoded_records(client)
                servo = watch_servo(client, 12.0) if args.mode == 'realtime' else None
                busy = busy_loops(args.stress)
                try:
                    summary = _run(args, client, procs, pids, records, task, servo)
                finally:
                    end_processes(busy)
                if servo is not None:
                    client.spin_until(lambda: False, 1.0)  # the last plant diagnostics
                    plant = servo.pop('plant')
                    servo.pop('_last')
                    summary['servo'] = dict(servo, **{k: plant.get(k) for k in (
                        'command_timeouts', 'late_samples', 'missed_samples', 'sample',
                        'foreign_commands', 'nonfinite_commands')})
                summary.update(mode=args.mode, stress_processes=args.stress)
                return summary
            finally:
                client.close()


def _run(args, client, procs, pids, records, task, servo=None):
    started = time.monotonic()
    done = calls_start = calls_ilc = 0
    learn = {'not_learned_from': 0, 'failed_calls': 0, 'errors': [], 'rms_first_last': []}
    start = peak = None
    next_line = args.progress_every
    while done < args.trials:
        if start is None and done >= args.warmup:
            start = rss_mb(pids)
            peak = dict(start)
            warmup = done
            print(f'[soak] warm-up done ({done} trials): rss MB '
                  f'{_fmt(start)}', flush=True)
        left = args.trials - done
        cycle = calls_start + calls_ilc
        if servo is not None or (cycle % 5 == 4 and left >= args.ilc_trials):
            ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0 * args.ilc_trials)
            _learned(learn, ok, reply, servo is None, done)
            done += len(reply.get('rms_error') or []) or 1  # a call failed at once: 1 trial
            calls_ilc += 1
        else:
            count = len(records['ids'])
            ok, reply = client.trigger('controller/start_trial')
            if not ok:
                raise RuntimeError(f'start_trial refused after {done} trials: {reply}')
            if not client.spin_until(lambda: len(records['ids']) > count, 60.0):
                raise RuntimeError(f'trial {reply.get("trial_id")} did not come back')
            done += 1
            calls_start += 1
        if not all(p.running() for p in procs):
            raise RuntimeError(f'a node exited after {done} trials\n{client.logs()}')
        if done >= next_line or done >= args.trials:
            now = rss_mb(pids)
            if peak is not None:
                peak = {k: max(peak[k], now[k]) for k in now}
            print(f'[soak] {done}/{args.trials} trials, {time.monotonic() - started:.0f} s, '
                  f'rss MB {_fmt(now)}', flush=True)
            next_line = done + args.progress_every
    client.spin_until(lambda: len(set(records['ids'])) >= done, 10.0)
    end = rss_mb(pids)
    if start is None:  # fewer trials than the warm-up
        start, peak, warmup = end, dict(end), done
    nodes = {node: {'pid': pids[node], 'rss_start_mb': round(start[node], 2),
                    'rss_end_mb': round(end[node], 2),
                    'rss_max_mb': round(max(peak[node], end[node]), 2),
                    'growth_fraction': round((end[node] - start[node]) / start[node], 4)}
             for node in NODES}
    return {'trials': done, 'warmup_trials': warmup,
            'seconds': round(time.monotonic() - started, 1), 'task': task,
            'start_trial_calls': calls_start, 'run_ilc_calls': calls_ilc,
            'records_seen': len(set(records['ids'])), 'records_refused': records['refused'],
            'aborted_trials': records['aborted'], 'record_samples': records['samples'],
            'learning': learn, 'nodes': nodes}


def _learned(learn, ok, reply, strict, done):
    """Count what one run_ilc call learned (lockstep: a failed call ends the soak)."""
    if not ok and strict:
        raise RuntimeError(f'run_ilc failed after {done} trials: {reply}')
    events = reply.get('events') or []
    learn['not_learned_from'] += sum('not learned from' in e for e in events)
    rms = reply.get('rms_error') or []
    if rms:
        learn['rms_first_last'].append([float(f'{rms[0]:.3g}'), float(f'{rms[-1]:.3g}')])
    if not ok:
        learn['failed_calls'] += 1
        learn['errors'].append(str(reply.get('error'))[:160])


def _fmt(values):
    return ', '.join(f'{k} {v:.1f}' for k, v in values.items())


def main(argv=None):
    """Run the soak and print the JSON summary as the last line."""
    args = parse_args(argv)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # The harness's clean-up runs on SIGTERM too, and on SIGINT also when this process was
    # started with SIGINT ignored (a background job of a non-interactive shell).
    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    try:
        summary = soak(args)
    except KeyboardInterrupt:
        print('[soak] interrupted; the node processes were ended', flush=True)
        return 130
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
