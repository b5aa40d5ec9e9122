"""
What every benchmark shares: progress and JSON output, machine load, memory, a ROS phase.

Every benchmark prints progress lines (:func:`progress`) and, as the very last line
of stdout, one JSON object (:func:`emit`) that carries :func:`machine`, the CPU the
rest of the machine used meanwhile. :class:`RosPhase` is one measurement on a ROS
domain of its own: child processes in a :class:`wirebonder_ff.processes.ProcessGroup`
(ended by process group, also on errors) and this process's rclpy node.
"""

import contextlib
import json
import math
import os
from pathlib import Path
import resource
import shutil
import tempfile
import time

import numpy as np

from ..processes import DEFAULT_CONFIG, ProcessGroup, ros_context, ros_environment
from ..ros_domains import reserved_domain

__all__ = ['DEFAULT_CONFIG', 'progress', 'emit', 'finite', 'machine', 'status_mb',
           'peak_rss_mb', 'reset_peak_rss', 'last_json', 'cpu_cores', 'RosPhase']


def progress(text):
    """Print a progress line (flushed at once)."""
    print(text, flush=True)


def emit(result):
    """Print the result as one JSON line (numpy values as plain numbers and lists)."""
    print(json.dumps(result, default=_json_default), flush=True)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def finite(value):
    """Return a float, or None for inf / NaN (JSON has neither)."""
    value = float(value)
    return value if math.isfinite(value) else None


def last_json(text):
    """Return the last line of ``text`` that is a JSON object, or an empty dict."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith('{'):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return {}


# -- machine load --------------------------------------------------------------------
def _cpu_snapshot():
    """Busy CPU seconds of the machine and of this process with its ended children."""
    busy = None
    try:
        with open('/proc/stat', encoding='ascii') as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
        # user nice system idle iowait irq softirq steal ...: all but idle and iowait
        busy = (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        pass
    own = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        own += usage.ru_utime + usage.ru_stime
    return time.monotonic(), busy, own


_START = _cpu_snapshot()


def machine(start=None):
    """
    Describe the machine during the run: cores, load, and how busy other processes were.

    ``other_processes_cpu_cores`` is the CPU time the whole machine spent minus what
    this process and the processes it started (once ended) spent, per wall second:
    0 on a quiet machine, up to the number of cores when others compete for it.
    """
    wall0, busy0, own0 = start or _START
    wall1, busy1, own1 = _cpu_snapshot()
    out = {'cpu_count': os.cpu_count(), 'load_average_1min': round(os.getloadavg()[0], 2)}
    if busy0 is not None and busy1 is not None and wall1 > wall0:
        out['other_processes_cpu_cores'] = round(
            max((busy1 - busy0) - (own1 - own0), 0.0) / (wall1 - wall0), 2)
    return out


def cpu_cores(before, after, seconds):
    """Return the CPU cores each process used between two ``cpu_seconds()`` snapshots."""
    return {name: round((after[name] - before[name]) / seconds, 3) for name in before
            if before[name] is not None and after.get(name) is not None and seconds > 0}


# -- memory --------------------------------------------------------------------------
def status_mb(key):
    """Return ``VmRSS`` / ``VmHWM`` of this process from /proc [MiB], or None."""
    try:
        with open('/proc/self/status', encoding='ascii') as handle:
            for line in handle:
                if line.startswith(key + ':'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def peak_rss_mb():
    """Return the peak resident set size of this process [MiB] (VmHWM, else ru_maxrss)."""
    peak = status_mb('VmHWM')
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return peak


def reset_peak_rss():
    """Reset the peak RSS to the current RSS (Linux clear_refs 5); return success."""
    try:
        with open('/proc/self/clear_refs', 'w', encoding='ascii') as handle:
            handle.write('5')
        return True
    except OSError:
        return False


# -- one measurement on a ROS domain of its own -------------------------------------
class RosPhase:
    """
    One measurement on a private domain: child processes and this process's rclpy node.

    Entering reserves a domain id (:func:`wirebonder_ff.ros_domains.reserved_domain`)
    and a temporary log directory; ``env`` is the children's environment
    (:func:`wirebonder_ff.processes.ros_environment`) and ``procs`` their
    :class:`~wirebonder_ff.processes.ProcessGroup` (output in ``log_dir/<name>.log``).
    :meth:`start_ros` starts this process's node on the domain. Leaving ends
    everything: the node, then every child by its process group, then the domain.
    """

    def __init__(self, name):
        self.name = name
        self.node = self.context = self.executor = None

    def __enter__(self):
        self._stack = contextlib.ExitStack()
        try:
            self.domain_id = self._stack.enter_context(reserved_domain())
            self.log_dir = Path(tempfile.mkdtemp(prefix=f'wbff_bench_{self.name}_'))
            self._stack.callback(shutil.rmtree, self.log_dir, True)
            self.env = ros_environment(self.domain_id, log_dir=self.log_dir / 'ros_log')
            self.procs = self._stack.enter_context(ProcessGroup(self.env, self.log_dir))
        except BaseException:
            self._stack.close()
            raise
        return self

    def start(self, cmd, name, **kwargs):
        """Start a child process (output merged into ``log_dir/<name>.log`` by default)."""
        kwargs.setdefault('merge_output', 'stdout' not in kwargs)
        return self.procs.start(cmd, name, **kwargs)

    def start_ros(self):
        """Initialise this process's rclpy context and node on the domain."""
        from rclpy.executors import SingleThreadedExecutor

        session = self._stack.enter_context(ros_context(self.domain_id,
                                                        self.env['ROS_LOG_DIR']))
        self.context = session.context
        self.node = session.create_node(f'benchmarks_{self.name}')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stack.callback(self.executor.shutdown, 1.0)
        return self.node

    def spin_until(self, predicate, timeout, what):
        """Spin until ``predicate()``; raise TimeoutError naming ``what`` if it does not."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f'{what}: nothing within {timeout:g} s{self.logs()}')
            self.procs.check_running()
            self.executor.spin_once(timeout_sec=0.05)

    def logs(self):
        """Return the end of every child's output, for error messages."""
        return self.procs.logs()

    def __exit__(self, *exc):
        self._stack.close()
        return False
