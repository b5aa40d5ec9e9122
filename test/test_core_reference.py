"""Quintic moves and tasks: closed forms, sampling, validation."""

import math

import numpy as np
from numpy.testing import assert_allclose
import pytest

from wirebonder_ff.core.reference import (homing_reference, quintic_duration,
                                          QUINTIC_PEAK_ACCELERATION, quintic_profile,
                                          task_reference, TaskSpec)


def numeric_derivatives(distance, duration, points=20001):
    t = np.linspace(0.0, duration, points)
    h = t[1] - t[0]
    s = quintic_profile(t, distance, duration)
    v = np.gradient(s, h)
    a = (s[2:] - 2.0 * s[1:-1] + s[:-2]) / h ** 2
    return t, s, v, a


@pytest.mark.parametrize('distance,duration', [(0.01, 0.05), (0.004, 0.02), (0.3, 1.7)])
def test_quintic_peak_acceleration_closed_form(distance, duration):
    _, s, v, a = numeric_derivatives(distance, duration)
    peak = 10.0 / math.sqrt(3.0) * distance / duration ** 2
    assert QUINTIC_PEAK_ACCELERATION == pytest.approx(10.0 / math.sqrt(3.0), rel=1e-15)
    assert np.max(np.abs(a)) == pytest.approx(peak, rel=1e-6)
    # Peak velocity 15/8 D/T; rest to rest, exactly D.
    assert np.max(v) == pytest.approx(15.0 / 8.0 * distance / duration, rel=1e-6)
    assert s[0] == 0.0 and s[-1] == pytest.approx(distance, rel=1e-15)
    # Clamped outside [0, T].
    assert quintic_profile(np.array([-1.0]), distance, duration)[0] == 0.0
    assert quintic_profile(np.array([2 * duration]), distance, duration)[0] == distance


@pytest.mark.parametrize('distance,peak', [(0.01, 20.0), (0.01, 80.0), (0.002, 5.0),
                                           (0.5, 1000.0)])
def test_quintic_duration_inverts_the_peak_acceleration(distance, peak):
    duration = quintic_duration(distance, peak)
    assert QUINTIC_PEAK_ACCELERATION * distance / duration ** 2 == pytest.approx(peak,
                                                                                 rel=1e-14)
    _, _, _, a = numeric_derivatives(distance, duration)
    assert np.max(np.abs(a)) == pytest.approx(peak, rel=1e-6)
    assert quintic_duration(-distance, peak) == pytest.approx(duration, rel=1e-15)


@pytest.mark.parametrize('rate', [1000.0, 2000.0, 3000.0])
@pytest.mark.parametrize('distances,accelerations', [
    ((0.01,), (50.0,)),
    ((0.01,) * 5, (20.0, 35.0, 50.0, 65.0, 80.0)),
    ((0.004, 0.02, 0.007), (50.0, 50.0, 30.0)),
])
def test_task_reference_shape_and_moves(rate, distances, accelerations):
    task = TaskSpec(distances=distances, accelerations=accelerations)
    ts = 1.0 / rate
    r = task_reference(task, ts)
    assert r.shape == (int(math.ceil(task.duration() / ts - 1e-9)) + 1,)
    assert r.size == math.ceil(round(task.duration() / ts, 6)) + 1
    assert r[0] == 0.0 and r[-1] == 0.0
    assert np.all(r >= 0.0)
    # Walk the moves: each reaches its distance and dwells there, then comes back.
    t = np.arange(r.size) * ts
    start = task.lead
    for d, acc in zip(distances, accelerations):
        dur = quintic_duration(d, acc)
        out = (t >= start) & (t <= start + dur + task.dwell)
        assert np.max(r[out]) == pytest.approx(d, rel=1e-12)
        at_dist = (t >= start + dur + 1e-9) & (t <= start + dur + task.dwell - 1e-9)
        assert_allclose(r[at_dist], d, rtol=1e-12)
        start += 2.0 * (dur + task.dwell)
    # Peak acceleration of every move (second difference, Ts small against T).
    acc_num = np.diff(r, 2) / ts ** 2
    assert np.max(np.abs(acc_num)) == pytest.approx(max(accelerations), rel=0.02)
    # The final settle is at rest.
    settle = task.settle_samples(ts)
    assert settle == int(round(task.settle * rate))
    assert np.all(r[-settle:] == 0.0)


def test_task_duration_closed_form():
    task = TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 80.0), dwell=0.03,
                    lead=0.005, settle=0.2)
    moves = sum(2.0 * quintic_duration(d, a) for d, a in zip(task.distances,
                                                             task.accelerations))
    assert task.duration() == pytest.approx(0.005 + moves + 3 * 0.03 + 0.2, rel=1e-14)


def test_task_reference_sample_limit():
    with pytest.raises(ValueError, match='exceeds the limit'):
        task_reference(TaskSpec(), 5e-4, max_samples=100)


@pytest.mark.parametrize('kwargs,match', [
    ({'distances': (0.01, 0.01), 'accelerations': (20.0,)}, 'equal length'),
    ({'distances': (), 'accelerations': ()}, 'non-empty'),
    ({'distances': (-0.01,), 'accelerations': (20.0,)}, 'task.distances'),
    ({'distances': (0.0,), 'accelerations': (20.0,)}, 'task.distances'),
    ({'distances': (2.0,), 'accelerations': (20.0,)}, 'task.distances'),
    ({'distances': (math.nan,), 'accelerations': (20.0,)}, 'task.distances'),
    ({'distances': (0.01,), 'accelerations': (0.0,)}, 'task.accelerations'),
    ({'distances': (0.01,), 'accelerations': (-5.0,)}, 'task.accelerations'),
    ({'distances': (0.01,), 'accelerations': (math.inf,)}, 'task.accelerations'),
    ({'dwell': -0.01}, 'task.dwell'),
    ({'lead': math.nan}, 'task.lead'),
    ({'settle': 11.0}, 'task.settle'),
])
def test_task_spec_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TaskSpec(**kwargs)


def test_task_id_stable_and_distinct():
    a = TaskSpec(distances=[0.01, 0.02], accelerations=[20, 50])
    b = TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 50.0))
    assert a.task_id == b.task_id
    assert len(a.task_id) == 12 and int(a.task_id, 16) >= 0
    # Stable across processes: a hash of the content, not of the object.
    assert TaskSpec().task_id == TaskSpec().task_id
    ids = {a.task_id,
           TaskSpec(distances=(0.01, 0.021), accelerations=(20.0, 50.0)).task_id,
           TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 51.0)).task_id,
           TaskSpec(distances=(0.02, 0.01), accelerations=(50.0, 20.0)).task_id,
           TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 50.0), dwell=0.03).task_id,
           TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 50.0), lead=0.0).task_id,
           TaskSpec(distances=(0.01, 0.02), accelerations=(20.0, 50.0), settle=0.2).task_id}
    assert len(ids) == 7


@pytest.mark.parametrize('start,velocity,target', [
    (3.5e-3, -0.09, 0.0), (-2e-2, 0.5, 0.0), (1e-3, 0.0, 1e-2), (0.0, 0.3, 0.0)])
def test_homing_reference_starts_from_the_stage_state_and_ends_at_rest(start, velocity,
                                                                       target):
    ts, accel, settle = 5e-4, 5.0, 0.05
    r = homing_reference(start, velocity, target, ts, accel, settle)
    rest = int(math.ceil(settle / ts))
    move = np.concatenate([[start], r[:-rest]])       # t = 0, Ts, ..., T
    assert np.all(r[-rest:] == target)
    # Starts where the stage is, at its velocity, without an acceleration step; ends
    # at the target at rest (the quintic's derivatives, to O(Ts) on the sample grid).
    assert move[1] - move[0] == pytest.approx(velocity * ts, abs=accel * ts ** 2)
    assert abs(move[2] - 2 * move[1] + move[0]) / ts ** 2 <= 0.1 * accel
    assert move[-1] == target
    assert abs(move[-1] - move[-2]) / ts <= accel * ts
    # The peak acceleration is respected, and the move is not much slower than needed.
    peak = np.max(np.abs(np.diff(move, 2))) / ts ** 2
    assert peak <= accel * (1 + 1e-9)
    assert peak >= 0.5 * accel or len(move) <= 12


def test_homing_reference_refuses_bad_input():
    with pytest.raises(ValueError, match='velocity'):
        homing_reference(0.0, math.nan, 0.0, 5e-4, 5.0, 0.0)
    with pytest.raises(ValueError, match='peak_acceleration'):
        homing_reference(0.0, 0.0, 1e-3, 5e-4, 0.0, 0.0)
