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
"""

import argparse
import json
from pathlib import Path
import signal
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'test'))  # the ROS test harness: domains, processes

NODES = ('plant_simulator', 'controller', 'ilc_learner')


def parse_args(argv=None):
    """Parse the command line."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', type=Path, default=REPO / 'config' / 'wirebonder_ff.yaml',
                        help='node-set configuration (node: ros__parameters: form)')
    parser.add_argument('--trials', type=int, default=200, help='trials in all')
    parser.add_argument('--warmup', type=int, default=10,
                        help='trials before the first memory sample (rounded up to a '
                        'whole call)')
    parser.add_argument('--ilc-trials', type=int, default=4, help='trials per run_ilc call')
    parser.add_argument('--moves', type=int, default=1,
                        help='keep the first N moves of the configured task (0: all)')
    parser.add_argument('--settle', type=float, default=0.05,
                        help='task.settle [s] (negative: as configured)')
    parser.add_argument('--progress-every', type=int, default=20, help='trials per line')
    return parser.parse_args(argv)


def build_params(args, folder):
    """Write the params file: the configuration, its task shortened, state in ``folder``."""
    import yaml
    from node_client import write_config
    data = yaml.safe_load(args.config.read_text(encoding='utf-8'))
    data = {node: data[node] for node in NODES if node in data}
    for node in NODES:
        data.setdefault(node, {'ros__parameters': {}})
    ctrl = data['controller']['ros__parameters']
    if args.moves > 0:
        for key in ('task.distances', 'task.accelerations'):
            if key in ctrl:
                ctrl[key] = list(ctrl[key])[:args.moves]
    if args.settle >= 0.0:
        ctrl['task.settle'] = float(args.settle)
    learner = data['ilc_learner']['ros__parameters']
    learner['ilc.trials'] = int(args.ilc_trials)
    learner['state_dir'] = str(folder / 'learner_state')
    task = {k: v for k, v in ctrl.items() if k.startswith('task.')}
    return write_config(folder / 'soak_params.yaml', data), task


def rss_mb(pids):
    """Return ``{node: resident set size [MB]}`` of the node processes."""
    import psutil
    return {node: psutil.Process(pid).memory_info().rss / 2 ** 20 for node, pid in pids.items()}


def decoded_records(client):
    """Collect trial ids from ``trial/record`` (a record that does not decode is counted)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from wirebonder_ff.nodes.messages import record_from_message
    seen = {'ids': [], 'refused': 0, 'aborted': 0}

    def decode(msg):
        try:
            record = record_from_message(msg)
        except ValueError:
            seen['refused'] += 1
            return
        seen['ids'].append(record.meta.get('trial_id'))
        seen['aborted'] += bool(record.meta.get('aborted'))

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    client.node.create_subscription(Float64MultiArray, 'trial/record', decode, qos)
    return seen


def soak(args):
    """Run the soak; return the summary dict."""
    from node_client import node_set
    from ros_harness import INSTALL_PREFIX, ros_context
    for exe in NODES:
        if not (INSTALL_PREFIX / 'lib' / 'wirebonder_ff' / exe).exists():
            raise SystemExit(f'{exe} is not in {INSTALL_PREFIX}: run bash scripts/setup.sh')
    with tempfile.TemporaryDirectory(prefix='wbff_soak_') as tmp:
        params, task = build_params(args, Path(tmp))
        print(f'[soak] {args.trials} trials, task {task}, run_ilc of {args.ilc_trials} '
              f'trials after every 4 start_trial calls', flush=True)
        with ros_context() as ros:
            with node_set(ros, params) as (client, procs):
                pids = {node: proc.pid for node, proc in zip(NODES, procs)}
                print(f'[soak] domain {ros.domain_id}, pids {pids}', flush=True)
                records = decoded_records(client)
                return _run(args, client, procs, pids, records, task)


def _run(args, client, procs, pids, records, task):
    started = time.monotonic()
    done = calls_start = calls_ilc = 0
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
        if cycle % 5 == 4 and left >= args.ilc_trials:
            ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0 * args.ilc_trials)
            if not ok:
                raise RuntimeError(f'run_ilc failed after {done} trials: {reply}')
            done += len(reply['rms_error'])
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
            'aborted_trials': records['aborted'], 'nodes': nodes}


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
