"""
Helpers for tests that run ROS 2 processes on a private DDS domain.

Every test process gets DDS domains of its own (:func:`allocate_domain_id`), child
processes get an environment that keeps discovery on loopback (:func:`ros_env`), and
processes started by :func:`launched` are always ended again, by the pid (process group)
of the process this module started, never by name. :func:`ros_context` gives the test
process itself an rclpy context on such a domain, so several tests can run in one pytest
process without seeing each other or anything else on the machine.

Examples
--------
>>> with ros_context() as ros:                                     # doctest: +SKIP
...     exe = install_executable('plant_simulator')
...     with launched([[exe]], ros.env) as (plant,):
...         plant.wait_for_output('ready', timeout=10.0)
...         node = ros.create_node('probe')

"""

import contextlib
import dataclasses
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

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

REPO_ROOT = Path(__file__).resolve().parents[1]
"""Root of the repository (the directory holding ``package.xml``)."""

INSTALL_PREFIX = REPO_ROOT / 'install' / 'wirebonder_ff'
"""Colcon install prefix of this package (``colcon build`` at the repository root)."""

from wirebonder_ff.ros_domains import allocate_domain_id, release_domain_id  # noqa: E402
from wirebonder_ff.ros_domains import DOMAIN_ID_MAX, DOMAIN_ID_MIN  # noqa: E402


def _prepend_path(value, *entries):
    parts = [p for p in (value or '').split(os.pathsep) if p]
    for entry in reversed(entries):
        entry = str(entry)
        if entry in parts:
            parts.remove(entry)
        parts.insert(0, entry)
    return os.pathsep.join(parts)


def ros_env(domain_id, base=None, **extra):
    """
    Build the environment for a child process that talks DDS.

    Parameters
    ----------
    domain_id : int
        The ``ROS_DOMAIN_ID`` for the child.
    base : mapping of str to str, optional
        Environment to start from; default ``os.environ``.
    **extra : str
        Further variables to set (they win over everything else).

    Returns
    -------
    dict of str to str
        ``base`` plus ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``ROS_DOMAIN_ID``,
        ``AMENT_PREFIX_PATH`` starting with the install prefix of this package and
        ``sys.prefix`` (where the ROS wheels register their packages),
        ``PYTHONUNBUFFERED=1``, uncoloured console logging and ``ROS_LOG_DIR`` in a
        temporary directory of the session. ``ROS_LOCALHOST_ONLY`` (deprecated) and
        ``ROS_STATIC_PEERS`` are removed.

    """
    env = dict(os.environ if base is None else base)
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.pop('ROS_STATIC_PEERS', None)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    env['AMENT_PREFIX_PATH'] = _prepend_path(
        env.get('AMENT_PREFIX_PATH'), INSTALL_PREFIX, sys.prefix)
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    env['ROS_LOG_DIR'] = str(_log_dir())  # not ~/.ros/log: gone with the test session
    env.update({k: str(v) for k, v in extra.items()})
    return env


_LOG_DIR = []


def _log_dir():
    """Return this test session's directory for ROS log files (removed at exit)."""
    if not _LOG_DIR:
        import atexit
        import shutil
        import tempfile
        path = tempfile.mkdtemp(prefix='wbff_test_ros_log_')
        atexit.register(shutil.rmtree, path, True)
        _LOG_DIR.append(path)
    return _LOG_DIR[0]


def install_executable(name):
    """
    Path of an executable in the colcon install tree (what ``ros2 run`` starts).

    Parameters
    ----------
    name : str
        Executable name, e.g. ``'plant_simulator'``.

    Returns
    -------
    str
        ``install/wirebonder_ff/lib/wirebonder_ff/<name>``.

    Notes
    -----
    Skips the calling test if the executable is missing (no ``colcon build`` yet).

    """
    path = INSTALL_PREFIX / 'lib' / 'wirebonder_ff' / name
    if not os.access(path, os.X_OK):
        import pytest
        pytest.skip(f'{path} is missing: run `bash scripts/setup.sh` (colcon build) first')
    return str(path)


@dataclasses.dataclass
class LaunchedProcess:
    """
    A process started by :func:`launched`, with its captured output.

    Attributes
    ----------
    name : str
        Label used in messages (the executable's base name unless given).
    cmd : list of str
        The command line.
    popen : subprocess.Popen
        The process; it leads its own session and process group (pgid == pid).
    stdout_path, stderr_path : pathlib.Path
        Files receiving the output while the context is open.

    """

    name: str
    cmd: list
    popen: subprocess.Popen
    stdout_path: Path
    stderr_path: Path
    _final_stdout: str = None
    _final_stderr: str = None

    @property
    def pid(self):
        """Process id (also its process group id)."""
        return self.popen.pid

    @property
    def returncode(self):
        """Exit status (negative: killed by that signal), ``None`` while running."""
        return self.popen.poll()

    def running(self):
        """Return whether the process has not exited yet."""
        return self.popen.poll() is None

    def _read(self, path, final):
        if final is not None:
            return final
        try:
            return path.read_text(errors='replace')
        except FileNotFoundError:
            return ''

    @property
    def stdout(self):
        """Everything the process wrote to stdout so far."""
        return self._read(self.stdout_path, self._final_stdout)

    @property
    def stderr(self):
        """Everything the process wrote to stderr so far."""
        return self._read(self.stderr_path, self._final_stderr)

    @property
    def log(self):
        """Stdout followed by stderr, for assertion messages."""
        return f'--- {self.name} stdout ---\n{self.stdout}--- {self.name} stderr ---\n' \
            f'{self.stderr}'

    def wait_for_output(self, pattern, timeout=10.0, stream='both'):
        """
        Wait until the output matches a regular expression.

        Parameters
        ----------
        pattern : str
            Regular expression searched in the output.
        timeout : float
            Seconds to wait.
        stream : {'both', 'stdout', 'stderr'}
            Which output to search.

        Returns
        -------
        re.Match
            The first match.

        Raises
        ------
        TimeoutError
            If nothing matched in time, or the process exited before it did.

        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            text = {'stdout': self.stdout, 'stderr': self.stderr}.get(
                stream, self.stdout + self.stderr)
            match = regex.search(text)
            if match:
                return match
            if not self.running():
                raise TimeoutError(
                    f'{self.name} exited ({self.returncode}) before printing '
                    f'{pattern!r}\n{self.log}')
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f'{self.name} did not print {pattern!r} within {timeout} s\n{self.log}')
            time.sleep(0.05)

    def _freeze_output(self):
        self._final_stdout = self.stdout
        self._final_stderr = self.stderr


def _signal_group(proc, sig):
    """Send ``sig`` to the process group led by ``proc`` (started by us), if any is left."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _wait_all(procs, timeout):
    deadline = time.monotonic() + timeout
    for proc in procs:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            proc.popen.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            pass
    return [p for p in procs if p.popen.poll() is None]


def _stop(procs, sigint_grace, sigterm_grace):
    """End ``procs``: SIGINT, then SIGTERM, then SIGKILL, each to the process's group."""
    alive = [p for p in procs if p.popen.poll() is None]
    for sig, grace in ((signal.SIGINT, sigint_grace), (signal.SIGTERM, sigterm_grace),
                       (signal.SIGKILL, 5.0)):
        if not alive:
            break
        for proc in alive:
            _signal_group(proc.popen, sig)
        alive = _wait_all(alive, grace)
    for proc in procs:
        # The leader is reaped; children it left behind in its group get SIGKILL.
        _signal_group(proc.popen, signal.SIGKILL)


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
    sigint_grace : float
        Seconds the processes get to exit after SIGINT (rclpy's clean shutdown).
    sigterm_grace : float
        Seconds after SIGTERM before SIGKILL.
    log_dir : str or pathlib.Path, optional
        Where to keep the output files; default a temporary directory that is removed
        on exit (the text stays readable through the handles).

    Yields
    ------
    list of LaunchedProcess
        One handle per command, in order.

    Notes
    -----
    Each process starts in its own session (``start_new_session=True``), so its pid is
    also its process group id. On exit, also by exception, every process still running
    gets SIGINT, then SIGTERM, then SIGKILL, sent to that process group; nothing is
    ever signalled by name. When the block raises, the output of every process is
    written to stderr.

    """
    if cmd_list and isinstance(cmd_list[0], (str, os.PathLike)):
        cmd_list = [cmd_list]
    own_dir = log_dir is None
    out_dir = Path(tempfile.mkdtemp(prefix='wbff_launched_') if own_dir else log_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    procs = []
    failed = False
    try:
        for i, cmd in enumerate(cmd_list):
            cmd = [str(c) for c in cmd]
            name = names[i] if names else os.path.basename(cmd[0])
            out_path = out_dir / f'{i:02d}_{name}.stdout'
            err_path = out_dir / f'{i:02d}_{name}.stderr'
            with open(out_path, 'wb') as out, open(err_path, 'wb') as err:
                popen = subprocess.Popen(
                    cmd, env=dict(env), cwd=str(cwd or REPO_ROOT), stdin=subprocess.DEVNULL,
                    stdout=out, stderr=err, start_new_session=True)
            procs.append(LaunchedProcess(name, cmd, popen, out_path, err_path))
        yield procs
    except BaseException:
        failed = True
        raise
    finally:
        _stop(procs, sigint_grace, sigterm_grace)
        for proc in procs:
            proc._freeze_output()
            if failed:
                sys.stderr.write(proc.log + '\n')
        if own_dir:
            shutil.rmtree(out_dir, ignore_errors=True)


@dataclasses.dataclass
class RosSession:
    """
    The test process's own rclpy context on a private domain, from :func:`ros_context`.

    Attributes
    ----------
    context : rclpy.context.Context
        The initialised context; pass it to nodes and executors.
    domain_id : int
        Its ``ROS_DOMAIN_ID``.
    env : dict of str to str
        Environment for child processes on the same domain (:func:`ros_env`).

    """

    context: object
    domain_id: int
    env: dict
    nodes: list = dataclasses.field(default_factory=list)

    def create_node(self, name, **kwargs):
        """
        Create an rclpy node in this context; it is destroyed with the session.

        Parameters
        ----------
        name : str
            Node name.
        **kwargs
            Passed on to ``rclpy.node.Node``.

        Returns
        -------
        rclpy.node.Node
            The node.

        """
        from rclpy.node import Node
        node = Node(name, context=self.context, **kwargs)
        self.nodes.append(node)
        return node


@contextlib.contextmanager
def ros_context(domain_id=None):
    """
    Run rclpy in the test process on a private domain, with a fresh context.

    Parameters
    ----------
    domain_id : int, optional
        Domain to use; default one from :func:`allocate_domain_id` (released on exit).

    Yields
    ------
    RosSession
        The context, its domain id and the matching child environment.

    Notes
    -----
    While the block runs, ``os.environ`` holds ``ROS_AUTOMATIC_DISCOVERY_RANGE``,
    ``ROS_DOMAIN_ID`` and ``AMENT_PREFIX_PATH`` as :func:`ros_env` sets them (rcl reads
    them at init); they are restored afterwards. rclpy's signal handlers are not
    installed, so Ctrl-C still reaches pytest. Nodes made with
    :meth:`RosSession.create_node` are destroyed before the context is shut down.

    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    own_id = domain_id is None
    if own_id:
        domain_id = allocate_domain_id()
    env = ros_env(domain_id)
    keys = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID', 'AMENT_PREFIX_PATH',
            'ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', 'ROS_LOG_DIR')
    saved = {k: os.environ.get(k) for k in keys}
    context = None
    session = None
    try:
        for k in keys:
            if k in env:
                os.environ[k] = env[k]
            else:
                os.environ.pop(k, None)
        context = Context()
        rclpy.init(context=context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        session = RosSession(context, domain_id, env)
        yield session
    finally:
        if session is not None:
            for node in reversed(session.nodes):
                node.destroy_node()
        if context is not None:
            context.try_shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if own_id:
            release_domain_id(domain_id)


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
