"""
Message formats of the node set: QoS, stamps, the trial record, replies, diagnostics.

The trial record (``trial/record``, std_msgs/Float64MultiArray) is encoded by
:func:`record_message` (the controller) and decoded and validated by
:func:`record_from_message` (the learner, the node driver, tests): rows r, y, e,
f, u [m, m, m, A, A], the trial metadata as JSON in ``layout.dim[0].label``.
"""

import json
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
import yaml

from ..core.trials import TrialRecord

__all__ = ['servo_qos', 'SERVO_QUEUE', 'record_qos', 'stamp_to_ns',
           'ns_to_stamp', 'record_message',
           'record_from_message', 'yaml_reply', 'publish_status']


#: Realtime servo samples queued per reader (8 ms at 2 kHz): a controller that fell behind
#: takes every encoder sample in order and answers the newest d; the plant takes every
#: command that came since its last deadline (with d > 1, two may come back to back).
SERVO_QUEUE = 16


def servo_qos(mode):
    """
    Return the QoS of ``encoder`` and ``current_command``.

    Lockstep must not lose a sample (reliable, a short queue); realtime must not
    retransmit stale ones (best effort) but keeps a queue of
    :data:`SERVO_QUEUE`, so a reader that was busy loses nothing.
    """
    if mode == 'lockstep':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SERVO_QUEUE,
                      reliability=ReliabilityPolicy.BEST_EFFORT)


def record_qos():
    """Return the QoS of trial records: reliable, kept for a late-joining learner."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=4,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stamp_to_ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(stamp, t_ns):
    """Write integer nanoseconds into a builtin_interfaces/Time in place."""
    stamp.sec = t_ns // 1_000_000_000
    stamp.nanosec = t_ns % 1_000_000_000


def record_message(record):
    """
    Encode a TrialRecord as std_msgs/Float64MultiArray.

    Parameters
    ----------
    record : wirebonder_ff.core.trials.TrialRecord
        The trial.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        Rows r, y, e, f, u, u_applied; metadata as JSON in ``layout.dim[0].label``.

    """
    signals = record.signals
    msg = Float64MultiArray()
    rows, n = signals.shape
    msg.layout.dim = [MultiArrayDimension(label=json.dumps(record.meta), size=rows,
                                          stride=rows * n),
                      MultiArrayDimension(label='sample', size=n, stride=n)]
    msg.data = np.ascontiguousarray(signals, dtype=float).ravel()
    return msg


def record_from_message(msg):
    """
    Decode and validate a ``trial/record`` message.

    Returns
    -------
    wirebonder_ff.core.trials.TrialRecord
        The trial.

    Raises
    ------
    ValueError
        If the layout, the sizes or the metadata are not those of a trial record,
        or a value is not finite.

    """
    dims = msg.layout.dim
    if len(dims) != 2 or dims[0].size not in (5, 6):
        raise ValueError('a trial record has 2 dimensions, the first of size 6 (or 5: a '
                         'record without u_applied)')
    rows = int(dims[0].size)
    try:
        meta = json.loads(dims[0].label)
    except json.JSONDecodeError as err:
        raise ValueError(f'trial metadata is not JSON: {err}') from None
    n = int(dims[1].size)
    data = np.asarray(msg.data, dtype=float)
    if (n < 1 and not meta.get('aborted')) or data.size != rows * n or \
            meta.get('samples', n) < n:
        raise ValueError(f'trial record has {data.size} values for {rows} x {n} samples')
    signals = data.reshape(rows, n)
    if not np.all(np.isfinite(signals)):
        raise ValueError('trial record has non-finite values')
    return TrialRecord(signals=signals, meta=meta)


def yaml_reply(response, success, **fields):
    """
    Fill a std_srvs/Trigger response with a YAML message a person reads.

    Parameters
    ----------
    response : std_srvs.srv.Trigger.Response
        The response to fill.
    success : bool
        Whether the call did what it was asked.
    **fields
        Content of the message (numbers, strings, lists, dicts).

    Returns
    -------
    std_srvs.srv.Trigger.Response
        The response.

    """
    response.success = bool(success)
    response.message = yaml.safe_dump(_jsonable(fields), sort_keys=False,
                                      default_flow_style=None, width=100).rstrip()
    return response


def _jsonable(value):
    return json.loads(json.dumps(value, default=_default))


def _default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def publish_status(node, publisher, what, level, message, values):
    """
    Publish one diagnostic_msgs/DiagnosticArray with a single status.

    Parameters
    ----------
    node : rclpy.node.Node
        The reporting node (its name and namespace label the status).
    publisher : rclpy.publisher.Publisher
        Publisher of ``diagnostics``.
    what : str
        What the status is about, e.g. ``servo loop``.
    level : bytes
        ``DiagnosticStatus.OK``, ``WARN`` or ``ERROR``.
    message : str
        One-line summary.
    values : dict
        Key-value pairs (floats to 6 significant digits).

    """
    status = DiagnosticStatus(level=level, name=f'{node.get_name()}: {what}', message=message,
                              hardware_id=node.get_namespace())
    status.values = [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
                     for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status = [status]
    publisher.publish(msg)
