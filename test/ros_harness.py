"""
Helpers for tests that run ROS 2 processes on a private DDS domain.

A thin test layer over :mod:`wirebonder_ff.processes` (the one definition of the
ROS environment, the install-tree executables and process groups). Every test
process gets DDS domains of its own (:func:`allocate_domain_id`), child processes
get an environment that keeps discovery on loopback (:func:`ros_env`), and
processes started by :func:`launched` are always ended again, by the pid (process
group) of the process this module started, never by name. :func:`ros_context`
gives the test process itself an rclpy context on such a domain, so several tests
can run in one pytest process without seeing each other or anything else on the
machine.

Examples
--------
>>> with ros_context() as ros:                                     # doctest: +SKIP
...     exe = install_executable('plant_simulator')
...     with launched([[exe]], ros.env) as (plant,):
...         plant.wait_for_output('ready', timeout=10.0)
...         node = ros.create_node('probe')

"""

import contextlib
import os
import sys
import time

from wirebonder_ff.processes import executable, INSTALL_PREFIX, ProcessGroup, REPO_ROOT
from wirebonder_ff.processes import ManagedProcess as LaunchedProcess
from wirebonder_ff.processes import ros_context, RosSession
from wirebonder_ff.processes import ros_environment as ros_env
from wirebonder_ff.ros_domains import allocate_domain_id, release_domain_id
from wirebonder_ff.ros_domains import DOMAIN_ID_MAX, DOMAIN_ID_MIN

__all__ = [
    'DOMAIN_ID_MAX',
    'DOMAIN_ID_MIN',
    'INSTALL_PREFIX',
    'REPO_ROOT',
    'LaunchedProcess',
    'RosSession',
    'allocate_domain_id',
    'install_executable',
    'launched',
    'release_domain_id',
    'ros_context',
    'ros_env',
    'spin_until',
]


def install_executable(name):
    """
    Return the path of an executable of the colcon install tree (what ``ros2 run`` starts).

    Skips the calling test if it is missing (no ``colcon build`` yet).
    """
    try:
        return executable(name)
    except FileNotFoundError as err:
        import pytest
        pytest.skip(str(err))


@contextlib.contextmanager
def launched(cmd_list, env, cwd=None, names=None, sigint_grace=5.0, sigterm_grace=3.0,
             log_dir=None):
    """
    Start processes and make sure they are ended when the block is left.

    Parameters
    ----------
    cmd_list : list of list of str
        One command line per process (a single command line is accepted too).
    env : mapping of str to str
        Environment for every process, normally from :func:`ros_env`.
    cwd : str or pathlib.Path, optional
        Working directory; default the repository root.
    names : list of str, optional
        Labels for messages; default the base names of the executables.
    sigint_grace, sigterm_grace : float
        Seconds after SIGINT (rclpy's clean shutdown) and after SIGTERM before SIGKILL.
    log_dir : str or pathlib.Path, optional
        Where to keep the output files; default a temporary directory that is removed
        on exit (the text stays readable through the handles).

    Yields
    ------
    list of LaunchedProcess
        One handle per command, in order.

    Notes
    -----
    A :class:`wirebonder_ff.processes.ProcessGroup`: each process leads its own
    session, and on exit, also by exception, gets SIGINT, SIGTERM, then SIGKILL,
    sent to its process group. When the block raises, the output of every process
    is written to stderr.

    """
    if cmd_list and isinstance(cmd_list[0], (str, os.PathLike)):
        cmd_list = [cmd_list]
    group = ProcessGroup(env, log_dir, cwd, sigint_grace, sigterm_grace)
    failed = False
    try:
        yield [group.start(cmd, names[i] if names else None) for i, cmd in enumerate(cmd_list)]
    except BaseException:
        failed = True
        raise
    finally:
        group.close()
        if failed:
            for proc in group.processes:
                sys.stderr.write(proc.log + '\n')


def spin_until(session, predicate, timeout=10.0, step=0.05, on_step=None):
    """
    Spin all nodes of a session until ``predicate()`` is true.

    Parameters
    ----------
    session : RosSession
        Session whose nodes are spun (single-threaded executor in its context).
    predicate : callable
        Called without arguments after every spin step.
    timeout : float
        Seconds before giving up.
    step : float
        Longest wait of one spin step [s].
    on_step : callable, optional
        Called before every step (e.g. to publish again until an answer arrives).

    Returns
    -------
    bool
        Whether ``predicate()`` became true in time.

    """
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=session.context)
    for node in session.nodes:
        executor.add_node(node)
    deadline = time.monotonic() + timeout
    try:
        while not predicate():
            if time.monotonic() > deadline:
                return False
            if on_step is not None:
                on_step()
            executor.spin_once(timeout_sec=step)
        return True
    finally:
        executor.shutdown(timeout_sec=1.0)
