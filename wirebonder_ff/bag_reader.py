"""
Reading trials back from a rosbag2 written by :mod:`wirebonder_ff.recording`.

:func:`iter_trial_records` and :func:`read_trial_records` read the trial
records of the ``<ns>/trial/record`` topic back (as :class:`BagTrial`), and
:func:`read_servo_streams` the ``<ns>/encoder`` and ``<ns>/current_command``
streams; a bad bag is refused with a
:class:`~wirebonder_ff.recording.BagError` that says what is wrong. The
topics, their types and the time stamps are described in
:mod:`wirebonder_ff.recording`.
"""

from pathlib import Path

import numpy as np

from .recording import (_record_codec, _typestore, BagError, JOINT_STATE_TYPE, RECORD_TOPIC,
                        RECORD_TYPE, topic_name)

__all__ = ['BagTrial', 'iter_trial_records', 'read_trial_records', 'read_servo_streams']


class BagTrial:
    """
    One trial read from a bag.

    Attributes
    ----------
    record : TrialRecord
        The decoded trial.
    topic : str
        The topic it came on.
    log_time : int
        Its log time in the bag [ns].
    index : int
        Its position among the records (0-based).

    """

    __slots__ = ('record', 'topic', 'log_time', 'index')

    def __init__(self, record, topic, log_time, index):
        self.record, self.topic, self.log_time, self.index = record, topic, log_time, index


def _open_reader(path):
    from rosbags.rosbag2 import Reader
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag (a folder with metadata.yaml)')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as err:  # noqa: B902 - rosbags raises several kinds; all mean "no bag"
        raise BagError(f'{path}: not a readable rosbag2: {type(err).__name__}: {err}') from None
    return reader


def _record_connection(reader, path, topic):
    conns = reader.connections
    found = {c.topic: c.msgtype for c in conns}
    if topic is None:
        wanted = [c for c in conns if c.topic == '/' + RECORD_TOPIC
                  or c.topic.endswith('/' + RECORD_TOPIC)]
        names = sorted({c.topic for c in wanted})
        if len(names) > 1:
            raise BagError(f'{path}: several trial-record topics ({", ".join(names)}): '
                           'choose one')
    else:
        wanted = [c for c in conns if c.topic == topic]
    if not wanted:
        shown = ', '.join(f'{t} ({m})' for t, m in sorted(found.items())) or 'none'
        raise BagError(f'{path}: missing topic '
                       f'{topic or "/" + RECORD_TOPIC + " (in any namespace)"} '
                       f'({RECORD_TYPE}); the bag has: {shown}')
    bad = [c for c in wanted if c.msgtype != RECORD_TYPE]
    if bad:
        raise BagError(f'{path}: topic {bad[0].topic} has type {bad[0].msgtype}, expected '
                       f'{RECORD_TYPE}')
    return wanted


def iter_trial_records(path, topic=None, task_id=None, mixed_tasks=False):
    """
    Yield the trial records of a bag, in log-time order, validated.

    Parameters
    ----------
    path : str or pathlib.Path
        The bag folder.
    topic : str, optional
        The record topic (default: the one topic ending in ``/trial/record``).
    task_id : str, optional
        Yield only the trials of this task.
    mixed_tasks : bool
        Allow trials of different tasks (otherwise a BagError when a second
        task appears and ``task_id`` is not given).

    Yields
    ------
    BagTrial
        The trial with its topic and log time.

    Raises
    ------
    BagError
        A missing bag or topic, a wrong message type, a message that does not
        decode or is not a valid trial record (layout, sizes, non-finite values,
        metadata without ``task_id``), or trials of different tasks mixed.

    """
    record_from_message = _record_codec()[1]
    reader = _open_reader(path)
    try:
        connections = _record_connection(reader, path, topic)
        ts = _typestore()
        first_task, index = None, 0
        for conn, log_time, raw in reader.messages(connections=connections):
            where = f'{path}: record {index} on {conn.topic} (log time {log_time} ns)'
            try:
                msg = ts.deserialize_cdr(raw, RECORD_TYPE)
                record = record_from_message(msg)
            except ValueError as err:
                raise BagError(f'{where}: {err}') from None
            except Exception as err:  # noqa: B902 - a CDR decoding error of any kind
                raise BagError(f'{where}: does not decode as {RECORD_TYPE}: '
                               f'{type(err).__name__}: {err}') from None
            index += 1
            rec_task = record.meta.get('task_id') if isinstance(record.meta, dict) else None
            if not isinstance(rec_task, str):
                raise BagError(f'{where}: the metadata has no task_id')
            if task_id is not None and rec_task != task_id:
                continue
            if first_task is None:
                first_task = rec_task
            elif rec_task != first_task and not mixed_tasks and task_id is None:
                raise BagError(f'{path}: trials of different tasks mixed: task_id '
                               f'{first_task} and {rec_task} (record {index - 1}); choose '
                               'one task')
            yield BagTrial(record, conn.topic, log_time, index - 1)
    finally:
        reader.close()


def read_trial_records(path, topic=None, task_id=None, mixed_tasks=False):
    """
    Return the trial records of a bag (see :func:`iter_trial_records`).

    Returns
    -------
    list of TrialRecord
        In log-time order.

    Raises
    ------
    BagError
        As :func:`iter_trial_records`, and when no trial is left.

    """
    records = [t.record for t in iter_trial_records(path, topic, task_id, mixed_tasks)]
    if not records:
        which = f' of task {task_id}' if task_id is not None else ''
        raise BagError(f'{path}: no trial records{which}')
    return records


def read_servo_streams(path, namespace=''):
    """
    Return the ``encoder`` and ``current_command`` streams of a bag.

    Returns
    -------
    dict
        ``{'encoder': (stamps, values), 'current_command': (stamps, values)}``:
        header stamps [ns] (int64) and ``position[0]`` [m] or ``effort[0]`` [A];
        also ``log_times`` of each as ``{topic: int64 array}`` under ``'log_times'``.

    Raises
    ------
    BagError
        If a stream is missing or is not sensor_msgs/msg/JointState.

    """
    reader = _open_reader(path)
    try:
        ts = _typestore()
        out, logs = {}, {}
        for name, field in (('encoder', 'position'), ('current_command', 'effort')):
            topic = topic_name(namespace, name)
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                raise BagError(f'{path}: missing topic {topic} ({JOINT_STATE_TYPE})')
            if conns[0].msgtype != JOINT_STATE_TYPE:
                raise BagError(f'{path}: topic {topic} has type {conns[0].msgtype}, '
                               f'expected {JOINT_STATE_TYPE}')
            stamps, values, log = [], [], []
            for _, log_time, raw in reader.messages(connections=conns):
                msg = ts.deserialize_cdr(raw, JOINT_STATE_TYPE)
                stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                values.append(float(getattr(msg, field)[0]))
                log.append(log_time)
            out[name] = (np.asarray(stamps, dtype=np.int64), np.asarray(values))
            logs[name] = np.asarray(log, dtype=np.int64)
        out['log_times'] = logs
        return out
    finally:
        reader.close()
