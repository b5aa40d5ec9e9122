"""
References: quintic point-to-point moves and multi-move tasks.

A move of distance ``D`` [m] follows the quintic (minimum-jerk) profile
``s(t) = D (10 tau^3 - 15 tau^4 + 6 tau^5)``, ``tau = t / T``, whose peak
acceleration is ``10 / sqrt(3) * D / T^2``; a move is therefore specified by its
distance and peak acceleration. A task is a list of moves, each going out and
coming back with a dwell after every segment; the last segment is followed
by a longer settle, so a trial ends where it starts, at rest, and the next trial
starts from the same state (the feedback loop, integrator included, settles).
"""

from dataclasses import dataclass, field
import hashlib
import json
import math

import numpy as np

__all__ = ['QUINTIC_PEAK_ACCELERATION', 'quintic_duration', 'quintic_profile',
           'TaskSpec', 'task_reference', 'homing_reference']

#: Peak acceleration of the unit quintic, ``max s''(tau)`` for ``D = T = 1``.
QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


def quintic_duration(distance, peak_acceleration):
    """
    Duration of a quintic move.

    Parameters
    ----------
    distance : float
        Move distance D [m] (sign ignored).
    peak_acceleration : float
        Peak acceleration [m/s^2], > 0.

    Returns
    -------
    float
        Duration T [s] such that ``max |s''| = peak_acceleration``.

    """
    return math.sqrt(QUINTIC_PEAK_ACCELERATION * abs(distance) / peak_acceleration)


def quintic_profile(t, distance, duration):
    """
    Position of a quintic move.

    Parameters
    ----------
    t : numpy.ndarray
        Time since the start of the move [s].
    distance : float
        Move distance [m].
    duration : float
        Move duration T [s].

    Returns
    -------
    numpy.ndarray
        Position [m]: 0 before the move, ``distance`` after it.

    """
    tau = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)
    return distance * tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


@dataclass(frozen=True)
class TaskSpec:
    """
    A motion task: out-and-back quintic moves with dwell.

    Attributes
    ----------
    distances : tuple of float
        Distance of each move [m], each > 0.
    accelerations : tuple of float
        Peak acceleration of each move [m/s^2], each > 0; same length.
    dwell : float
        Rest after every segment but the last [s].
    lead : float
        Rest before the first move [s].
    settle : float
        Rest after the last segment [s], long enough for the loop to settle.

    """

    distances: tuple = field(default=(0.01,) * 5)
    accelerations: tuple = field(default=(20.0, 35.0, 50.0, 65.0, 80.0))
    dwell: float = 0.02
    lead: float = 0.01
    settle: float = 0.1

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        d = tuple(float(v) for v in self.distances)
        a = tuple(float(v) for v in self.accelerations)
        object.__setattr__(self, 'distances', d)
        object.__setattr__(self, 'accelerations', a)
        if len(d) == 0 or len(d) != len(a):
            raise ValueError(
                f'task.distances ({len(d)}) and task.accelerations ({len(a)}) must be '
                'non-empty and of equal length')
        for name, values, hi in (('task.distances', d, 1.0),
                                 ('task.accelerations', a, 1e4)):
            for v in values:
                if not (math.isfinite(v) and 0.0 < v <= hi):
                    raise ValueError(f'{name} value {v!r} must be in (0, {hi}]')
        for name in ('dwell', 'lead', 'settle'):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ValueError(f'task.{name} = {v!r} must be in [0, 10] s')

    @property
    def task_id(self):
        """Short stable hash of the task, to match trial records to tasks."""
        text = json.dumps([self.distances, self.accelerations, self.dwell, self.lead,
                           self.settle])
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def duration(self):
        """Total duration of the task [s]."""
        total = self.lead + self.settle - self.dwell
        for d, a in zip(self.distances, self.accelerations):
            total += 2.0 * (quintic_duration(d, a) + self.dwell)
        return total

    def settle_samples(self, sample_time):
        """Return the number of samples of the final settle."""
        return int(round(self.settle / sample_time))


def task_reference(task, sample_time, max_samples=10_000_000):
    """
    Sample a task at the servo rate.

    Parameters
    ----------
    task : TaskSpec
        The task.
    sample_time : float
        Ts [s].
    max_samples : int
        Refuse tasks longer than this many samples.

    Returns
    -------
    numpy.ndarray
        Reference r [m], length ``N = ceil(duration / Ts) + 1``, ``r[0] = r[-1] = 0``.

    """
    n = int(math.ceil(task.duration() / sample_time - 1e-9)) + 1
    if n > max_samples:
        raise ValueError(f'task of {n} samples exceeds the limit of {max_samples}')
    t = np.arange(n) * sample_time
    r = np.zeros(n)
    start = task.lead
    for d, a in zip(task.distances, task.accelerations):
        duration = quintic_duration(d, a)
        r += quintic_profile(t - start, d, duration)
        start += duration + task.dwell
        r -= quintic_profile(t - start, d, duration)
        start += duration + task.dwell
    r[-1] = 0.0
    return r


def homing_reference(start, velocity, target, sample_time, peak_acceleration, settle):
    """
    Bring a stage from a moving start back to rest at a target: a quintic with v0.

    ``p(t) = start + velocity t + c3 t^3 + c4 t^4 + c5 t^5`` reaches ``target`` at
    rest (``p' = p'' = 0``) at ``t = T``; ``p''(0) = 0``, so following it from
    where the stage is asks for no step in force. T is the shortest (to 5 %) whose
    peak acceleration on the sample grid is at most ``peak_acceleration``.

    Parameters
    ----------
    start : float
        Position now [m].
    velocity : float
        Velocity now [m/s].
    target : float
        Position to come to rest at [m].
    sample_time : float
        Ts [s].
    peak_acceleration : float
        Largest acceleration of the move [m/s^2], > 0.
    settle : float
        Rest at the target after the move [s].

    Returns
    -------
    numpy.ndarray
        The reference at ``t = Ts, 2 Ts, ...`` [m]: the move, then ``target`` for
        ``settle``; its last sample is ``target``.

    """
    for name, value in (('start', start), ('velocity', velocity), ('target', target)):
        if not math.isfinite(value):
            raise ValueError(f'homing: {name} = {value!r} must be finite')
    if not (peak_acceleration > 0.0 and math.isfinite(peak_acceleration)):
        raise ValueError(f'homing: peak_acceleration = {peak_acceleration!r} must be > 0')
    distance = target - start
    duration = max(quintic_duration(distance, peak_acceleration),
                   2.0 * abs(velocity) / peak_acceleration, 10.0 * sample_time)
    while True:
        n = int(math.ceil(duration / sample_time))
        duration = n * sample_time
        tt = duration
        m = np.array([[tt ** 3, tt ** 4, tt ** 5],
                      [3 * tt ** 2, 4 * tt ** 3, 5 * tt ** 4],
                      [6 * tt, 12 * tt ** 2, 20 * tt ** 3]])
        c3, c4, c5 = np.linalg.solve(m, [distance - velocity * tt, -velocity, 0.0])
        t = np.arange(1, n + 1) * sample_time
        acceleration = 6 * c3 * t + 12 * c4 * t ** 2 + 20 * c5 * t ** 3
        if np.max(np.abs(acceleration)) <= peak_acceleration:
            break
        duration *= 1.05
    move = start + velocity * t + c3 * t ** 3 + c4 * t ** 4 + c5 * t ** 5
    move[-1] = target
    rest = np.full(int(math.ceil(settle / sample_time)), float(target))
    return np.concatenate([move, rest])
