"""
The command line of the benchmarks: ``python -m wirebonder_ff.benchmarks SUBCOMMAND ...``.

Also the ``benchmarks`` executable. The subcommands and their JSON keys are
described in :mod:`wirebonder_ff.benchmarks`.
"""

import argparse
import signal
import sys

from .common import DEFAULT_CONFIG, emit
from .noilc import LIFTED_MAX_SAMPLES

__all__ = ['main']


def _parser():
    parser = argparse.ArgumentParser(
        prog='benchmarks', description='Benchmarks of the performance targets. Progress '
        'lines first; the last line of stdout is one JSON object.')
    sub = parser.add_subparsers(dest='command', required=True, metavar='{noilc,fit,loop}')
    p = sub.add_parser('noilc', help='NOILC update time, memory and exactness')
    p.add_argument('--samples', type=int, default=1_000_000, help='trial length N')
    p.add_argument('--repeats', type=int, default=5, help='timed updates (median)')
    p.add_argument('--sweep', action='store_true', help='N = 1e4, 1e5, 1e6 and growth')
    p.add_argument('--lifted', choices=('auto', 'yes', 'no'), default='auto',
                   help=f'compare with the lifted oracle (auto: N <= {LIFTED_MAX_SAMPLES})')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('fit', help='Wiener fit time and optimum against a dense grid')
    p.add_argument('--samples', type=int, default=100_000, help='data length N')
    p.add_argument('--grid', type=int, default=None,
                   help='points per axis of the dense grid check (default 200; 0 = skip; '
                   'the sweep skips it unless given)')
    p.add_argument('--zoom', type=int, default=51, help='points per axis of the zoom grid')
    p.add_argument('--repeats', type=int, default=1, help='timed fits (median)')
    p.add_argument('--threads', type=int, default=2, help='threads for the grid')
    p.add_argument('--sweep', action='store_true', help='N = 1e4, 1e5, 1e6 and growth')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('loop', help='servo loop through the node set (DDS, loopback)')
    p.add_argument('--mode', choices=('lockstep', 'realtime'), required=True)
    p.add_argument('--seconds', type=float, default=10.0, help='measured time [s]')
    p.add_argument('--rate', type=float, default=1000.0, help='realtime servo rate [Hz]')
    p.add_argument('--bringup', action='store_true',
                   help='lockstep: also the one-process bringup')
    p.add_argument('--monitoring', choices=('on', 'off', 'both'), default='both',
                   help='lockstep: monitoring.publish settings to measure')
    p.add_argument('--trials', action='store_true',
                   help='realtime: run trials during the window')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('_pingpong')
    p.add_argument('--role', choices=('echo', 'drive'), required=True)
    p.add_argument('--seconds', type=float, default=5.0)
    p.add_argument('--warmup', type=float, default=0.5)
    p.add_argument('--executor', choices=('single', 'multi', 'events'), default='single')
    p.add_argument('--commands', action='store_true',
                   help='drive: measure one burst per "run SECONDS" line on stdin')
    p.add_argument('--qos', choices=('lockstep', 'realtime'), default='lockstep')
    p.add_argument('--rate', type=float, default=0.0,
                   help='drive: publish periodically at this rate [Hz] (0 = free running)')
    p.add_argument('--priority', type=int, default=0, help='SCHED_FIFO priority (0 = off)')
    p.add_argument('--delay', type=int, default=1,
                   help='drive: the answer to sample k is due by deadline k + delay')
    return parser


def _run(args):
    """Run the benchmark the arguments name; return its result."""
    from .fit import bench_fit
    from .lockstep import bench_lockstep
    from .noilc import bench_noilc
    from .realtime import bench_realtime
    from .sweep import sweep

    if args.command == 'noilc':
        if args.sweep:
            return sweep('noilc', ['--repeats', args.repeats, '--config', args.config])
        lifted = {'auto': None, 'yes': True, 'no': False}[args.lifted]
        return bench_noilc(args.samples, args.repeats, args.config, lifted=lifted)
    if args.command == 'fit':
        if args.sweep:
            extra = ['--grid', args.grid or 0, '--zoom', args.zoom, '--repeats',
                     args.repeats, '--threads', args.threads, '--config', args.config]
            return sweep('fit', extra)
        grid = 200 if args.grid is None else args.grid
        return bench_fit(args.samples, grid, args.zoom, args.repeats, args.config,
                         threads=args.threads)
    if args.mode == 'lockstep':
        return bench_lockstep(args.seconds, args.bringup, args.monitoring, args.config)
    return bench_realtime(args.rate, args.seconds, args.trials, args.config)


def main(argv=None):
    """
    Run one benchmark from the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 on success, 1 if the benchmark failed, 2 on bad arguments.

    """
    args = _parser().parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, so the processes a benchmark started are ended.
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: leave the handlers alone
        previous = _terminate
    try:
        if args.command == '_pingpong':
            from .pingpong import pingpong_main
            return pingpong_main(args)
        result = _run(args)
    except (RuntimeError, TimeoutError, ValueError, OSError) as err:
        print(f'benchmarks: error: {err}', file=sys.stderr, flush=True)
        emit({'benchmark': args.command, 'error': str(err)})
        return 1
    finally:
        if previous is not _terminate:
            signal.signal(signal.SIGTERM, previous)
    emit(result)
    return 0


def _terminate(signum, frame):
    raise KeyboardInterrupt(f'signal {signum}')
