"""
Trials as rosbag2: write trial records (and their servo streams) and read them back.

A bag written here is what ``ros2 bag record`` writes from the node set, in MCAP
storage (rosbag2 format version 9), written with the pure-Python ``rosbags``
library, so no ROS install is needed to write or read it, and ``ros2 bag info``,
``ros2 bag play``, Foxglove and PlotJuggler read it.

Topics (``<ns>`` is the node set's namespace, '' at the root):

``<ns>/trial/record`` : std_msgs/msg/Float64MultiArray
    One message per trial, encoded by the controller's own codec
    (:func:`_record_codec`): rows r, y, e, f, u [m, m, m, A, A], the trial
    metadata as JSON in ``layout.dim[0].label`` (``task_id``, ``trial_id``,
    ``feedforward``, ...). Logged at the end of its trial.
``<ns>/encoder``, ``<ns>/current_command`` : sensor_msgs/msg/JointState
    Only with ``servo_streams``: the trial's samples reconstructed from the
    record, ``header.stamp`` = t_k, ``encoder.position[0]`` = y_k [m],
    ``current_command.effort[0]`` = u_k [A], joint name ``x``. The encoder's
    ``effort`` (the current a drive reports it applied) is not in the record
    and is left empty.

Time: trial i's samples are at ``t_k = start_i + k Ts``; its record is logged
at ``start_i + N Ts``. ``start_i`` is the wall clock when the trial is written
minus its duration, or one sample after the previous trial's record when trials
come faster than real time (the offline simulation), so every topic's log times
are strictly increasing.

:func:`~wirebonder_ff.bag_reader.iter_trial_records` and
:func:`~wirebonder_ff.bag_reader.read_trial_records` (module
:mod:`wirebonder_ff.bag_reader`) read the records back and refuse a bad bag
with a :class:`BagError` that says what is wrong.
"""

import contextlib
import math
from pathlib import Path
import shutil
import time

import numpy as np

__all__ = ['BagError', 'RECORD_TOPIC', 'RECORD_TYPE', 'JOINT_STATE_TYPE', 'STORAGE',
           'TrialBagWriter', 'RecordingBackend', 'topic_name', 'new_bag_path', 'recorded',
           'record_driver']

RECORD_TOPIC = 'trial/record'
RECORD_TYPE = 'std_msgs/msg/Float64MultiArray'
JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
SERVO_TOPICS = ('encoder', 'current_command')
STORAGE = 'mcap'
BAG_VERSION = 9  # rosbag2 metadata version of Jazzy and Kilted


class BagError(ValueError):
    """A bag cannot be written or is not a bag of trial records (the message says why)."""


def _record_codec():
    """
    Return the controller's trial-record codec and the record topic's QoS.

    Returns
    -------
    tuple
        ``(record_message, record_from_message, record_qos)``: TrialRecord to
        std_msgs/Float64MultiArray, back (validating), and the QoS profile.

    """
    from .nodes.messages import record_from_message, record_message, record_qos
    return record_message, record_from_message, record_qos


def _typestore():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_KILTED)


def topic_name(namespace, relative):
    """
    Return the fully qualified topic of a node set's relative topic.

    Parameters
    ----------
    namespace : str
        '' or '/' (root) or e.g. ``/axis_x``.
    relative : str
        E.g. ``trial/record``.

    """
    ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{ns}/{relative}'


def _qos(reliable, depth, transient_local):
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth,
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


def new_bag_path(directory, name):
    """
    Return a path for a new bag ``<directory>/<YYYYmmdd-HHMMSS>_<name>`` that does not exist.

    A ``_2``, ``_3``, ... suffix is added when two bags start in the same second.
    """
    base = Path(directory).expanduser() / f'{time.strftime("%Y%m%d-%H%M%S")}_{name}'
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f'{base.name}_{n}')
    return path


def _remove_old_bag(path):
    """Remove a previous bag at ``path`` (only a folder holding bag files and nothing else)."""
    if not path.exists():
        return
    entries = list(path.iterdir()) if path.is_dir() else None
    if entries is None or any(e.is_dir() or e.suffix not in ('.yaml', '.mcap', '.db3')
                              for e in entries):
        raise BagError(f'{path} exists and is not a bag written here: not overwriting it')
    shutil.rmtree(path)


class TrialBagWriter:
    """
    Write trial records to a new rosbag2 (MCAP), one message per trial.

    Parameters
    ----------
    path : str or pathlib.Path
        The bag folder to create (it must not exist, unless ``overwrite``).
    sample_time : float
        Ts of the trials [s], for the stamps t_k.
    namespace : str
        Namespace of the node set ('' = root): prefixes the topic names.
    servo_streams : bool
        Also write the trial's ``encoder`` and ``current_command`` streams.
    overwrite : bool
        Replace an existing bag at ``path`` (a folder of bag files only).

    Raises
    ------
    BagError
        If the bag cannot be created.

    """

    def __init__(self, path, sample_time, namespace='', servo_streams=False, overwrite=False):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        if not (sample_time > 0.0 and math.isfinite(sample_time)):
            raise BagError(f'sample_time must be a positive number of seconds, got '
                           f'{sample_time!r}')
        self.path = Path(path)
        self.sample_time = float(sample_time)
        self.period_ns = int(round(1e9 * self.sample_time))
        self.servo_streams = bool(servo_streams)
        self.trials = 0
        self._ts = _typestore()
        self._last_ns = 0
        try:
            if overwrite:
                _remove_old_bag(self.path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = Writer(self.path, version=BAG_VERSION,
                                  storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (OSError, WriterError) as err:
            raise BagError(f'cannot create the bag {self.path}: {err}') from None
        self._record = self._writer.add_connection(
            topic_name(namespace, RECORD_TOPIC), RECORD_TYPE, typestore=self._ts,
            offered_qos_profiles=[_qos(True, 4, True)])  # the controller's record_qos
        self._servo = {}
        if self.servo_streams:
            for topic in SERVO_TOPICS:
                self._servo[topic] = self._writer.add_connection(
                    topic_name(namespace, topic), JOINT_STATE_TYPE, typestore=self._ts,
                    offered_qos_profiles=[_qos(True, 10, False)])  # lockstep servo_qos

    def write(self, record):
        """
        Append one trial.

        Parameters
        ----------
        record : TrialRecord
            The trial, as the controller publishes it.

        """
        if self._writer is None:
            raise BagError(f'{self.path} is closed')
        record_message = _record_codec()[0]
        msg = record_message(record)
        n = int(record.signals.shape[1])
        start = max(time.time_ns() - n * self.period_ns, self._last_ns + self.period_ns)
        if self._servo:
            self._write_streams(record, start)
        end = start + n * self.period_ns
        self._writer.write(self._record, end, self._serialize_record(msg))
        self._last_ns = end
        self.trials += 1

    def _serialize_record(self, msg):
        types = self._ts.types
        layout = types['std_msgs/msg/MultiArrayLayout'](
            dim=[types['std_msgs/msg/MultiArrayDimension'](label=d.label, size=d.size,
                                                           stride=d.stride)
                 for d in msg.layout.dim],
            data_offset=msg.layout.data_offset)
        bag_msg = types[RECORD_TYPE](layout=layout,
                                     data=np.asarray(msg.data, dtype=np.float64))
        return self._ts.serialize_cdr(bag_msg, RECORD_TYPE)

    def _write_streams(self, record, start):
        types = self._ts.types
        joint, header, stamp = (types[JOINT_STATE_TYPE], types['std_msgs/msg/Header'],
                                types['builtin_interfaces/msg/Time'])
        empty = np.zeros(0, dtype=np.float64)
        y, u = record.signals[1], record.signals[4]
        for k in range(y.size):
            t = start + k * self.period_ns
            head = header(stamp=stamp(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
                          frame_id='')
            for topic, pos, eff in (('encoder', y[k:k + 1], empty),
                                    ('current_command', empty, u[k:k + 1])):
                msg = joint(header=head, name=['x'], position=pos, velocity=empty,
                            effort=eff)
                self._writer.write(self._servo[topic], t,
                                   self._ts.serialize_cdr(msg, JOINT_STATE_TYPE))

    def close(self):
        """Finish the bag (writes ``metadata.yaml``); safe to call twice."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def __enter__(self):
        """Return the writer."""
        return self

    def __exit__(self, *exc):
        """Close the bag."""
        self.close()


class RecordingBackend:
    """
    A trial backend that writes every trial it runs to a bag.

    Wraps any trial backend of :mod:`wirebonder_ff.core.learning` (``run(spec)``
    returning a TrialRecord); every other attribute is the wrapped backend's.

    Parameters
    ----------
    backend : object
        The trial backend.
    writer : TrialBagWriter
        Where the trials go.

    """

    def __init__(self, backend, writer):
        self.__dict__['_backend'] = backend
        self.__dict__['writer'] = writer

    def __getattr__(self, name):
        """Return the wrapped backend's attribute."""
        return getattr(self._backend, name)

    def __setattr__(self, name, value):
        """Set the attribute on the wrapped backend."""
        setattr(self._backend, name, value)

    def run(self, spec):
        """Run one trial on the wrapped backend and record it."""
        record = self._backend.run(spec)
        self.writer.write(record)
        return record


@contextlib.contextmanager
def recorded(backend, directory, name, servo_streams=False, namespace=''):
    """
    Record the trials of a block into a new bag, when ``directory`` is set.

    Parameters
    ----------
    backend : object
        A trial backend whose ``sample_time`` is known.
    directory : str
        Where the new bag goes (:func:`new_bag_path`); '' = no recording.
    name : str
        End of the bag's folder name, e.g. ``ilc_learner_run_ilc``.
    servo_streams : bool
        Also write the servo streams.
    namespace : str
        Namespace of the node set (topic names).

    Yields
    ------
    object
        ``backend`` itself, or a :class:`RecordingBackend` around it; the bag is
        closed (complete, with ``metadata.yaml``) when the block ends, also by an
        exception.

    """
    if not directory:
        yield backend
        return
    writer = TrialBagWriter(new_bag_path(directory, name), backend.sample_time, namespace,
                            servo_streams)
    try:
        yield RecordingBackend(backend, writer)
    finally:
        writer.close()


def record_driver(driver, writer):
    """
    Record every trial a ``reproduce`` driver runs.

    The offline driver's trial backend is wrapped (:class:`RecordingBackend`); the
    node-set driver (it has a ``node``) gets a subscription to ``trial/record``
    that writes every record the controller publishes.

    Parameters
    ----------
    driver : object
        An :class:`~wirebonder_ff.reproduce.OfflineDriver` or a node-set driver.
    writer : TrialBagWriter
        Where the trials go.

    Returns
    -------
    callable
        ``detach()``: stop recording (the node-set driver: once no record came
        for half a second, at most 3 s); call it before closing the writer.

    """
    node = getattr(driver, 'node', None)
    if node is None:
        backend = driver.backend
        driver.backend = RecordingBackend(backend, writer)

        def detach():
            driver.backend = backend
        return detach
    from std_msgs.msg import Float64MultiArray
    _, record_from_message, record_qos = _record_codec()
    last = [time.monotonic()]

    def on_record(msg):
        try:
            record = record_from_message(msg)
        except ValueError as err:
            node.get_logger().error(f'trial record not recorded: {err}')
            return
        last[0] = time.monotonic()
        writer.write(record)

    sub = node.create_subscription(Float64MultiArray, RECORD_TOPIC, on_record, record_qos())

    def detach(quiet=0.5, timeout=3.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() - last[0] < quiet and time.monotonic() < deadline:
            time.sleep(0.05)
        node.destroy_subscription(sub)
    return detach
