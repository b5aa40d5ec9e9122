"""
Commands sent ahead (``servo.continuation_samples``): closed form and what late commands do.

:meth:`ServoController.continuation` is checked against its closed form (the last
feedback term held, the feedforward followed, clipped to u_max; the last command
held outside tracking). In a simulated trial of the delay-2 loop where bursts of
commands come late, a plant that continues the newest command (as the realtime
plant does with ``effort[1:]``) is compared with one that holds it, both against
the same trial with every command on time.
"""

from fixtures import small_config, TWO_MOVES
import numpy as np
import pytest
from wirebonder_ff.core.config import servo_from
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.trials import CommandDelay

CFG = small_config(dict(TWO_MOVES, error_limit=0.05))
TS = CFG.plant.sample_time


def _servo_and_task():
    servo = servo_from(CFG['controller'], TS)
    r = task_reference(CFG.task, TS)
    m = CFG.nominal_model
    spec = FeedforwardSpec('linear', theta=(m.damping / m.motor_constant,
                                            m.mass / m.motor_constant))
    f, _ = compute_feedforward(spec, r, TS, CFG['controller']['servo.delay_samples'])
    return servo, r, f


def test_continuation_closed_form():
    servo, r, f = _servo_and_task()
    out = np.zeros(8)
    servo.last_command = 0.25
    servo.continuation(out)
    assert np.all(out == 0.25)  # not tracking: the last command held
    servo.begin_trial(r, f)
    k = 0
    while servo.sample_in_trial < 300:  # 1 um behind r: the integrator winds up
        u = servo.step(r[servo.sample_in_trial] - 1e-6)
        k = servo.sample_in_trial - 1
    assert abs(u) < servo.u_max
    fb = u - f[k]
    servo.continuation(out)
    assert np.allclose(out, fb + f[k + 1:k + 9], rtol=0, atol=1e-12)
    # Clipped to u_max; past the trial's end f stays at its last value.
    servo.u_max = abs(fb) + 0.5 * np.max(np.abs(f[k + 1:k + 9]))
    servo.continuation(out)
    assert np.allclose(out, np.clip(fb + f[k + 1:k + 9], -servo.u_max, servo.u_max))
    servo.u_max = 12.0
    long = np.zeros(r.size)
    servo.continuation(long)
    assert np.allclose(long[-5:], fb + f[-1]) and np.allclose(long[:8], fb + f[k + 1:k + 9])
    servo.step(np.nan)  # a rejected reading: the last command held
    servo.continuation(out)
    assert np.all(out == servo.last_command)


def _trial(late, continued, ahead=24):
    """One delay-2 trial; ``late[k]``: command k comes late (the newest is continued/held)."""
    servo, r, f = _servo_and_task()
    plant = HammersteinPlant(CFG.plant)
    line = CommandDelay(CFG['controller']['servo.delay_samples'])
    servo.begin_trial(r, f)
    cont, newest, u_newest, k = np.zeros(ahead), 0, 0.0, 0
    while servo.active:
        u = servo.step(plant.measurement, line.applied)
        if not (k < late.size and late[k]):
            newest, u_newest, applied = k, u, u
            servo.continuation(cont)
        elif continued:
            applied = cont[min(k - newest, ahead) - 1]
        else:
            applied = u_newest
        plant.advance(line.push(applied))
        k += 1
    return servo.take_record()


@pytest.mark.parametrize('burst', [5, 20])
def test_continued_late_commands_do_a_fraction_of_what_held_ones_do(burst):
    n = task_reference(CFG.task, TS).size
    late = np.zeros(n, dtype=bool)
    for start in range(150, n - 100, 173):  # bursts through the moves and the dwells
        late[start:start + burst] = True
    on_time = _trial(np.zeros(n, dtype=bool), True)
    held = _trial(late, False)
    continued = _trial(late, True)
    effect_held = np.sqrt(np.mean((held.e - on_time.e) ** 2))
    effect_continued = np.sqrt(np.mean((continued.e - on_time.e) ** 2))
    # The record sees the late samples either way (u_applied differs from u).
    assert continued.meta['late'] > 0.5 * np.count_nonzero(late)
    # Held, a late command misses the feedforward's change (~f' Ts per sample); continued,
    # only the feedback's change (measured 0.019 / 0.016 of the held effect, from a trial
    # whose feedback term is large: 14 um rms error).
    assert effect_continued < 0.05 * effect_held, (effect_continued, effect_held)
