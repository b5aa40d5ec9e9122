"""
The benchmarks run: each subcommand once on a tiny size, its last line is the JSON.

No timing is asserted here (benchmarks are run on demand, see
``python -m wirebonder_ff.benchmarks --help``); only that every subcommand works,
prints progress and ends with one JSON object carrying its keys, plus the two
correctness figures that do not depend on the machine: NOILC equals the lifted
solution at N = 2000, and the fit is at least as good as every point of a dense grid.
The loop subcommands start DDS processes on domains they reserve themselves, with
discovery on loopback, and end them by process group.
"""

import json
import math
import os
import subprocess
import sys

import pytest
from wirebonder_ff.benchmarks import main
from wirebonder_ff.processes import executable, ProcessGroup


def _installed_benchmarks():
    """Return the ``benchmarks`` executable of the install tree (what ros2 run starts)."""
    try:
        return executable('benchmarks')
    except FileNotFoundError:
        return None


def _run(args, timeout, executable=None):
    """Run the benchmarks in a fresh process; return (progress lines, JSON result)."""
    cmd = [str(executable)] if executable else [sys.executable, '-m', 'wirebonder_ff.benchmarks']
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    # Our own child's group, never by name: SIGINT first (with time to spare), so that
    # the benchmark ends the node processes it started (they lead sessions of their own).
    with ProcessGroup(env, sigint_grace=20.0) as group:
        proc = group.start(cmd + [str(a) for a in args], 'benchmarks', stdout=subprocess.PIPE)
        out, _ = proc.popen.communicate(timeout=timeout)
    assert proc.returncode == 0, f'{args} failed ({proc.returncode}):\n{out}\n{proc.stderr}'
    lines = out.strip().splitlines()
    assert len(lines) >= 2, f'{args}: expected progress lines and a JSON line:\n{out}'
    result = json.loads(lines[-1])
    assert isinstance(result, dict), lines[-1]
    return lines[:-1], result


def _check_keys(result, keys):
    missing = [k for k in keys if k not in result]
    assert not missing, f'missing {missing} in {result}'


@pytest.mark.timeout(120)
def test_noilc_small_equals_lifted_solution():
    progress, result = _run(['noilc', '--samples', 2000, '--repeats', 3], 110)
    _check_keys(result, ('samples', 'seconds', 'setup_seconds', 'peak_rss_mb',
                         'max_rel_error_vs_lifted'))
    assert result['samples'] == 2000
    assert result['seconds'] > 0.0 and result['peak_rss_mb'] > 0.0
    assert result['max_rel_error_vs_lifted'] <= 1e-8
    assert any('lifted' in line for line in progress)


@pytest.mark.timeout(120)
def test_fit_small_is_the_grid_optimum():
    args = ['fit', '--samples', 5000, '--grid', 40, '--zoom', 21]
    _, result = _run(args, 110, executable=_installed_benchmarks())
    _check_keys(result, ('samples', 'seconds', 'cost', 'grid_cost_ratio', 'theta', 'phi'))
    assert result['samples'] == 5000
    assert result['cost'] > 0.0 and math.isfinite(result['cost'])
    assert 0.0 < result['grid_cost_ratio'] <= 1.0001


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_loop_lockstep_runs():
    _, result = _run(['loop', '--mode', 'lockstep', '--seconds', 2, '--monitoring', 'on'], 170)
    _check_keys(result, ('raw_round_trip_hz', 'loop_hz', 'ratio'))
    assert result['raw_round_trip_hz'] > 0.0 and result['loop_hz'] > 0.0
    assert result['ratio'] == pytest.approx(result['loop_hz'] / result['raw_round_trip_hz'])


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_loop_realtime_runs():
    _, result = _run(['loop', '--mode', 'realtime', '--rate', 500, '--seconds', 2], 110)
    _check_keys(result, ('samples', 'deadline_miss_fraction', 'period_jitter_us_p50',
                         'period_jitter_us_p99', 'period_jitter_us_max', 'latency_us_p99'))
    assert result['samples'] > 0
    # <= 1 with the plant's missed_samples; late + overruns (older plants) may count twice.
    assert 0.0 <= result['deadline_miss_fraction'] <= 2.0
    # The plain-rclpy floor of the same run, and the scheduling the servo processes got.
    for key in ('floor_miss_fraction', 'floor_late_fraction', 'floor_overrun_fraction'):
        assert 0.0 <= result[key] <= 1.0, (key, result[key])
    assert result['floor_miss_fraction'] <= \
        result['floor_late_fraction'] + result['floor_overrun_fraction'] + 1e-12
    assert result['scheduling'].startswith(('SCHED_FIFO', 'SCHED_OTHER')), result['scheduling']


def test_bad_arguments_end_with_a_json_error(capsys):
    assert main(['noilc', '--samples', '1']) == 1
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert 'error' in json.loads(last)
