"""
The processes of the node set: names, ROS environment, executables, params files, groups.

Everything that starts, finds or talks to the nodes goes through this module: the
node classes take their default names from it; the ``reproduce`` node driver, the
benchmarks, the tests' harness and ``scripts/soak.py`` build the environment of a
DDS process with :func:`ros_environment`, find the executables of the colcon
install tree with :func:`executable` / :func:`command`, write parameters files with
:func:`write_params_file` and start and end processes with :class:`ProcessGroup`
(each process in its own process group, output in files, ended by its pid: SIGINT,
then SIGTERM, then SIGKILL; never by name). :func:`ros_context` gives the calling
process an rclpy context on a private domain. The module imports without rclpy
(rclpy is only imported by :func:`ros_context`).
"""

import atexit
import contextlib
import copy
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

from .ros_domains import allocate_domain_id, release_domain_id

__all__ = ['PLANT_SIMULATOR', 'CONTROLLER', 'ILC_LEARNER', 'NODE_NAMES', 'REPO_ROOT',
           'INSTALL_PREFIX', 'DEFAULT_CONFIG', 'ROS_ENVIRONMENT_KEYS', 'ros_environment',
           'applied_environment', 'executable', 'command', 'write_params_file',
           'ManagedProcess', 'ProcessGroup', 'RosSession', 'ros_context']

PLANT_SIMULATOR = 'plant_simulator'
CONTROLLER = 'controller'
ILC_LEARNER = 'ilc_learner'
NODE_NAMES = (PLANT_SIMULATOR, CONTROLLER, ILC_LEARNER)
"""The three nodes (and executables) of the node set, in start order."""

REPO_ROOT = Path(__file__).resolve().parents[1]
"""Root of the source tree (the directory holding ``package.xml``)."""

INSTALL_PREFIX = REPO_ROOT / 'install' / 'wirebonder_ff'
"""Colcon install prefix of this package (``colcon build`` at the repository root)."""

DEFAULT_CONFIG = REPO_ROOT / 'config' / 'wirebonder_ff.yaml'
"""The default configuration (``node: ros__parameters:`` form)."""

ROS_ENVIRONMENT_KEYS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID', 'AMENT_PREFIX_PATH',
                        'ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', 'ROS_LOG_DIR')
"""The variables rcl reads at init that :func:`applied_environment` sets and restores."""

_MODULES = {PLANT_SIMULATOR: 'wirebonder_ff.nodes.plant_simulator',
            CONTROLLER: 'wirebonder_ff.nodes.controller',
            ILC_LEARNER: 'wirebonder_ff.nodes.ilc_learner',
            'bringup': 'wirebonder_ff.nodes.bringup',
            'reproduce': 'wirebonder_ff.reproduce', 'benchmarks': 'wirebonder_ff.benchmarks'}
_ROS_EXECUTABLES = NODE_NAMES + ('bringup',)
_SESSION_LOG_DIR = []


# -- environment ------------------------------------------------------------------------
def _prepend_path(value, *entries):
    parts = [p for p in (value or '').split(os.pathsep) if p]
    for entry in reversed([str(e) for e in entries]):
        if entry in parts:
            parts.remove(entry)
        parts.insert(0, entry)
    return os.pathsep.join(parts)


def _session_log_dir():
    """Return this process's directory for ROS log files (removed at exit)."""
    if not _SESSION_LOG_DIR:
        path = tempfile.mkdtemp(prefix='wbff_ros_log_')
        atexit.register(shutil.rmtree, path, True)
        _SESSION_LOG_DIR.append(path)
    return _SESSION_LOG_DIR[0]


def ros_environment(domain_id=None, base=None, log_dir=None, **extra):
    """
    Return the environment of a process that talks DDS: loopback, a domain of its own.

    ``base`` (default ``os.environ``) with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``,
    ``ROS_DOMAIN_ID`` (``domain_id``, else the one ``base`` sets, else one reserved
    for this process by :func:`wirebonder_ff.ros_domains.allocate_domain_id`),
    ``AMENT_PREFIX_PATH`` starting with :data:`INSTALL_PREFIX` and ``sys.prefix``
    (where the ROS wheels register their packages), ``ROS_LOG_DIR`` (``log_dir``,
    else the one ``base`` sets, else a temporary directory of this process removed
    at exit: never ``~/.ros/log``), ``PYTHONUNBUFFERED=1``, uncoloured console
    logging and the ``extra`` variables; ``ROS_LOCALHOST_ONLY`` (deprecated) and
    ``ROS_STATIC_PEERS`` are removed.

    """
    env = dict(os.environ if base is None else base)
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.pop('ROS_STATIC_PEERS', None)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
    elif not env.get('ROS_DOMAIN_ID'):
        env['ROS_DOMAIN_ID'] = str(allocate_domain_id())
    env['AMENT_PREFIX_PATH'] = _prepend_path(env.get('AMENT_PREFIX_PATH'), INSTALL_PREFIX,
                                             sys.prefix)
    if log_dir is not None:
        env['ROS_LOG_DIR'] = str(log_dir)
    elif not env.get('ROS_LOG_DIR'):
        env['ROS_LOG_DIR'] = _session_log_dir()
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    env.update({k: str(v) for k, v in extra.items()})
    return env


@contextlib.contextmanager
def applied_environment(env):
    """Put the :data:`ROS_ENVIRONMENT_KEYS` of ``env`` into ``os.environ`` for the block."""
    saved = {k: os.environ.get(k) for k in ROS_ENVIRONMENT_KEYS}
    try:
        for key in ROS_ENVIRONMENT_KEYS:
            if key in env:
                os.environ[key] = env[key]
            else:
                os.environ.pop(key, None)
        yield env
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# -- executables and params files ------------------------------------------------------
def executable(name):
    """
    Return the path of an executable of the colcon install tree (what ``ros2 run`` starts).

    Raises
    ------
    FileNotFoundError
        If it is not installed (no ``colcon build`` yet: run ``bash scripts/setup.sh``).

    """
    path = INSTALL_PREFIX / 'lib' / 'wirebonder_ff' / name
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f'{path} is missing: run `bash scripts/setup.sh` '
                                '(colcon build) first')
    return str(path)


def command(name, params_file=None, ros_args=(), fallback=False):
    """
    Return the command line of an executable, with ``--ros-args`` for the node executables.

    ``name`` is a node executable, ``bringup``, ``reproduce`` or ``benchmarks``;
    ``params_file`` is passed as ``--params-file``, ``ros_args`` as further
    ``--ros-args`` arguments (``-r __ns:=/x``, ``-p name:=value``). With
    ``fallback``, a missing install tree gives ``python -m <module>`` instead of
    :class:`FileNotFoundError`.

    """
    try:
        cmd = [executable(name)]
    except FileNotFoundError:
        if not fallback:
            raise
        cmd = [sys.executable, '-m', _MODULES[name]]
    if name in _ROS_EXECUTABLES or params_file is not None or ros_args:
        cmd.append('--ros-args')
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    return cmd + [str(a) for a in ros_args]


def write_params_file(path, config=DEFAULT_CONFIG, overrides=None, nodes=None, node_key=None,
                      validate=False):
    """
    Write a ROS parameters file for the node set.

    The learner's ``state_dir`` (where it keeps what it learned) is set to a folder
    next to ``path`` unless the configuration sets it: a file written here never
    lets a node read or write the state under ``~/.ros`` that other runs keep.

    ``config`` is a configuration file or ``{node: {'ros__parameters': {...}}}``;
    ``overrides`` (``{node: {name: value}}``) are applied on top; ``nodes`` keeps
    only these nodes (each gets an entry); ``node_key`` maps a node name to the key
    written (e.g. ``/axis_x/controller``); ``validate`` refuses, with
    :class:`ValueError`, what the nodes would refuse
    (:func:`wirebonder_ff.core.config.config_from_dict`). Returns ``path``.

    """
    import yaml

    path = Path(path)
    if isinstance(config, (str, os.PathLike)):
        data = yaml.safe_load(Path(config).read_text(encoding='utf-8')) or {}
    else:
        data = copy.deepcopy(dict(config))
    if nodes is not None:
        data = {node: data.get(node) or {'ros__parameters': {}} for node in nodes}
    for node, values in (overrides or {}).items():
        data.setdefault(node, {'ros__parameters': {}})['ros__parameters'].update(values)
    learner = (data.get(ILC_LEARNER) or {}).get('ros__parameters')
    if learner is not None:
        learner.setdefault('state_dir', str(path.parent / f'{path.stem}_learner_state'))
    if validate:
        from .core.config import config_from_dict
        config_from_dict(data, str(path))
    out = {(node_key(k) if node_key else k): v for k, v in data.items()}
    path.write_text(yaml.safe_dump(out, sort_keys=False), encoding='utf-8')
    return path


# -- process groups --------------------------------------------------------------------
@dataclasses.dataclass
class ManagedProcess:
    """
    A process started by :meth:`ProcessGroup.start`, with its output files.

    Attributes
    ----------
    name : str
        Label used in messages.
    cmd : list of str
        The command line.
    popen : subprocess.Popen
        The process; it leads its own session and process group (pgid == pid).
    stdout_path, stderr_path : pathlib.Path or None
        Files receiving the output (None: a pipe, or stderr merged into stdout).

    """

    name: str
    cmd: list
    popen: subprocess.Popen
    stdout_path: Path = None
    stderr_path: Path = None
    _final: dict = None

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

    def _read(self, key, path):
        if self._final is not None:
            return self._final[key]
        try:
            return path.read_text(errors='replace') if path is not None else ''
        except FileNotFoundError:
            return ''

    @property
    def stdout(self):
        """Everything the process wrote to its stdout file so far."""
        return self._read('stdout', self.stdout_path)

    @property
    def stderr(self):
        """Everything the process wrote to its stderr file so far."""
        return self._read('stderr', self.stderr_path)

    @property
    def log(self):
        """Stdout followed by stderr, for messages."""
        return f'--- {self.name} stdout ---\n{self.stdout}--- {self.name} stderr ---\n' \
            f'{self.stderr}'

    def wait_for_output(self, pattern, timeout=10.0, stream='both'):
        """
        Wait until the output (``'stdout'``, ``'stderr'`` or ``'both'``) matches a regex.

        Returns the first :class:`re.Match`; raises TimeoutError if nothing matched in
        time or the process exited before it did.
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
                raise TimeoutError(f'{self.name} exited ({self.returncode}) before printing '
                                   f'{pattern!r}\n{self.log}')
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f'{self.name} did not print {pattern!r} within {timeout} s\n{self.log}')
            time.sleep(0.05)

    def freeze(self):
        """Keep the output read so far, so it stays readable when the files are removed."""
        self._final = {'stdout': self.stdout, 'stderr': self.stderr}

    def cpu_seconds(self):
        """User + system CPU seconds of the running process (from /proc), or None."""
        try:
            with open(f'/proc/{self.pid}/stat', encoding='ascii') as handle:
                fields = handle.read().rsplit(')', 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
        except (OSError, ValueError, IndexError):
            return None


def _signal_group(pid, sig):
    """Send ``sig`` to the process group led by ``pid`` (a process we started), if any."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


class ProcessGroup:
    """
    Processes started in sessions of their own, ended by their process group.

    Every process gets ``env`` (default ``os.environ``; normally from
    :func:`ros_environment`) and ``cwd`` (default :data:`REPO_ROOT`); its output goes
    to files in ``log_dir`` (default a temporary directory removed by :meth:`close`;
    the output stays readable through the handles). :meth:`stop` (also on leaving a
    ``with`` block, by exception too) sends every process still running SIGINT
    (rclpy's clean shutdown), after ``sigint_grace`` seconds SIGTERM, after
    ``sigterm_grace`` SIGKILL, each to its process group, and finally SIGKILL to
    the groups for children a leader left behind.

    """

    def __init__(self, env=None, log_dir=None, cwd=None, sigint_grace=5.0, sigterm_grace=3.0):
        self.env = dict(os.environ if env is None else env)
        self._own_dir = log_dir is None
        self.log_dir = Path(tempfile.mkdtemp(prefix='wbff_processes_') if self._own_dir
                            else log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.cwd = str(cwd or REPO_ROOT)
        self.grace = (sigint_grace, sigterm_grace)
        self.processes = []

    def start(self, cmd, name=None, merge_output=False, stdin=None, stdout=None):
        """
        Start ``cmd`` in a session of its own; return its :class:`ManagedProcess`.

        The output goes to ``log_dir/<name>.stdout`` and ``.stderr`` (one
        ``<name>.log`` with ``merge_output``); ``stdin`` / ``stdout`` may be
        ``subprocess.PIPE`` (text mode) for processes driven through pipes.
        """
        cmd = [str(c) for c in cmd]
        name = name or os.path.basename(cmd[0])
        stem = name if all(p.name != name for p in self.processes) else \
            f'{name}_{len(self.processes)}'
        out_path = None if stdout is not None else \
            self.log_dir / (f'{stem}.log' if merge_output else f'{stem}.stdout')
        err_path = None if merge_output else self.log_dir / f'{stem}.stderr'
        with contextlib.ExitStack() as files:
            out = stdout if out_path is None else files.enter_context(open(out_path, 'wb'))
            err = subprocess.STDOUT if merge_output else \
                files.enter_context(open(err_path, 'wb'))
            popen = subprocess.Popen(cmd, env=self.env, cwd=self.cwd,
                                     stdin=subprocess.DEVNULL if stdin is None else stdin,
                                     stdout=out, stderr=err, start_new_session=True,
                                     text=stdin is not None or stdout is not None)
        proc = ManagedProcess(name, cmd, popen, out_path, err_path)
        self.processes.append(proc)
        return proc

    def check_running(self):
        """Raise RuntimeError, with the end of its output, if a process has exited."""
        for proc in self.processes:
            if not proc.running():
                raise RuntimeError(f'{proc.name} exited ({proc.returncode}):\n'
                                   f'{proc.log[-3000:]}')

    def cpu_seconds(self):
        """Return ``{name: CPU seconds so far}`` of the running processes."""
        return {p.name: p.cpu_seconds() for p in self.processes if p.running()}

    def logs(self, tail=3000):
        """Return the end of every process's output, for messages."""
        return ''.join(f'\n{p.log[-tail:]}' for p in self.processes)

    def stop(self):
        """End every process: SIGINT, SIGTERM, SIGKILL to its group, with grace periods."""
        alive = [p for p in self.processes if p.running()]
        for sig, grace in ((signal.SIGINT, self.grace[0]), (signal.SIGTERM, self.grace[1]),
                           (signal.SIGKILL, 5.0)):
            if not alive:
                break
            for proc in alive:
                _signal_group(proc.pid, sig)
            deadline = time.monotonic() + grace
            for proc in alive:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            alive = [p for p in alive if p.running()]
        for proc in self.processes:
            _signal_group(proc.pid, signal.SIGKILL)  # children the leader left behind
            for pipe in (proc.popen.stdin, proc.popen.stdout):
                if pipe is not None:
                    with contextlib.suppress(OSError):
                        pipe.close()

    def close(self):
        """Stop the processes, keep their output in the handles, remove an own log dir."""
        self.stop()
        for proc in self.processes:
            proc.freeze()
        if self._own_dir:
            shutil.rmtree(self.log_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# -- this process's rclpy context ------------------------------------------------------
@dataclasses.dataclass
class RosSession:
    """
    This process's rclpy context on a private domain, from :func:`ros_context`.

    ``context`` (an initialised ``rclpy.context.Context``) is on ``domain_id``;
    ``env`` is the environment of child processes on the same domain; ``nodes``
    are the nodes of :meth:`create_node`, destroyed with the session.

    """

    context: object
    domain_id: int
    env: dict
    nodes: list = dataclasses.field(default_factory=list)

    def create_node(self, name, **kwargs):
        """Create an rclpy node in this context (``kwargs`` go to ``rclpy.node.Node``)."""
        from rclpy.node import Node
        node = Node(name, context=self.context, **kwargs)
        self.nodes.append(node)
        return node


@contextlib.contextmanager
def ros_context(domain_id=None, log_dir=None):
    """
    Run rclpy in this process on a private domain, with a fresh context.

    Yields a :class:`RosSession` on ``domain_id`` (default one reserved for the
    block), with ``ROS_LOG_DIR`` ``log_dir`` (see :func:`ros_environment`). While
    the block runs, ``os.environ`` holds the DDS variables of the domain
    (:func:`applied_environment`; rcl reads them at init). rclpy's signal handlers
    are not installed, so Ctrl-C reaches the caller as KeyboardInterrupt. Nodes of
    :meth:`RosSession.create_node` are destroyed before the context is shut down.

    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    own_id = domain_id is None
    if own_id:
        domain_id = allocate_domain_id()
    context = session = None
    try:
        env = ros_environment(domain_id, log_dir=log_dir)
        with applied_environment(env):
            context = Context()
            rclpy.init(context=context, domain_id=domain_id,
                       signal_handler_options=SignalHandlerOptions.NO)
            session = RosSession(context, domain_id, env)
            try:
                yield session
            finally:
                for node in reversed(session.nodes):
                    node.destroy_node()
                context.try_shutdown()
    finally:
        if own_id:
            release_domain_id(domain_id)
