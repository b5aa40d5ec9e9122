"""
Under what a learned state was learned, and what of it still holds elsewhere.

A learner state file records the conditions of its learning (``learned_under``):
the servo rate [Hz], the nominal model (``model.*``), the feedback gains and the
task. Loaded on another machine or after a change, it is never applied silently:
:func:`check_learned_state` compares it with the current conditions and keeps
only what still holds, per item:

- the NOILC signal (learned f, its reference, the next f, the rms history) is
  specific to all of them: it is a sampled signal of one task, learned through
  SP_hat (nominal model with its drive delay and current loop, feedback, loop
  delay ``servo.delay_samples``): any difference drops it;
- the Wiener and linear fits and the ILC-BF parameters (theta, phi) are physical
  feedforward parameters of the plant (A per m/s^2, per m/s, ...): a task, a model
  or a feedback change does not change the plant, so they are kept (with a
  warning: a new fit under the new SP_hat would weigh the errors differently);
  a servo-rate change drops them (sampling effects, ZOH delay and the plant's
  delay in samples are absorbed into theta at the rate they were fitted at).

A state without ``learned_under`` (written before it existed) is kept, with a
warning that it could not be checked.
"""

from dataclasses import asdict

__all__ = ['DEPENDS', 'learning_context', 'differences', 'check_learned_state']

DEPENDS = {'noilc': ('task', 'servo_rate_hz', 'model', 'feedback', 'loop_delay'),
           'fit': ('servo_rate_hz',),
           'ilc_bf': ('servo_rate_hz',)}
"""Learned item -> the conditions it depends on (a difference in one drops it)."""

_MODEL_FIELDS = ('mass', 'motor_constant', 'damping', 'flex_frequency_hz', 'flex_damping',
                 'delay_samples', 'current_loop_hz')
#: What a model field missing from a stored context was (states written before it).
_MODEL_DEFAULTS = {'delay_samples': 0.0, 'current_loop_hz': 0.0, 'flex_frequency_hz': [],
                   'flex_damping': []}


def _plain(value):
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return float(value) if isinstance(value, (int, float)) else value


def learning_context(nominal_model, sample_time=None, gains=None, task_id=None,
                     loop_delay=None):
    """
    Describe the conditions of learning as a JSON-serialisable dict.

    Parameters
    ----------
    nominal_model : object
        The learner's nominal model (``mass`` [kg], ``motor_constant`` [N/A],
        ``damping`` [N s/m], flex modes if it has them).
    sample_time : float, optional
        Servo sample time [s] (the controller's); None: unknown.
    gains : wirebonder_ff.core.feedback.PidGains, optional
        The controller's feedback; None: unknown.
    task_id : str, optional
        The task's id; None: unknown.
    loop_delay : int, optional
        The loop delay ``servo.delay_samples`` [samples]; None: unknown.

    Returns
    -------
    dict
        ``{'model': {...}, 'servo_rate_hz': ..., 'feedback': {...}, 'task': ...,
        'loop_delay': ...}``; unknown entries are left out.

    """
    out = {'model': {k: _plain(getattr(nominal_model, k)) for k in _MODEL_FIELDS
                     if hasattr(nominal_model, k)}}
    if sample_time is not None:
        out['servo_rate_hz'] = float(round(1.0 / sample_time, 9))
    if gains is not None:
        out['feedback'] = {k: float(v) for k, v in asdict(gains).items()}
    if task_id is not None:
        out['task'] = task_id
    if loop_delay is not None:
        out['loop_delay'] = int(loop_delay)
    return out


def differences(stored, current):
    """
    Return ``{condition: (stored, current)}`` for the conditions known to both that differ.

    Numbers compare with a relative tolerance of 1e-9 (a round trip through YAML or
    JSON is not a change).
    """
    def same(a, b):
        if isinstance(a, dict) and isinstance(b, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list) and isinstance(b, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        if isinstance(a, float) and isinstance(b, float):
            return abs(a - b) <= 1e-9 * max(abs(a), abs(b))
        return a == b

    def model(m):  # a stored model without a newer field had its default
        return {**{k: v for k, v in _MODEL_DEFAULTS.items() if k not in m}, **m}

    stored, current = dict(stored), dict(current)
    for ctx in (stored, current):
        if isinstance(ctx.get('model'), dict):
            ctx['model'] = model(ctx['model'])
    return {k: (stored[k], current[k]) for k in DEPENDS['noilc']
            if k in stored and k in current and not same(stored[k], current[k])}


def _has(learner, item):
    if item == 'noilc':
        return learner.reference is not None or bool(learner.noilc_rms)
    if item == 'fit':
        return learner.wiener is not None or learner.linear is not None
    return bool(learner.ilc_bf)


def _drop(learner, item):
    if item == 'noilc':
        learner.reference = learner.feedforward = learner.next_feedforward = None
        learner.feedforward_error = None
        learner.task_id = None
        learner.noilc_rms = []
    elif item == 'fit':
        learner.wiener = learner.linear = None
    else:
        learner.ilc_bf = {}


def check_learned_state(learner, sample_time=None, gains=None, task_id=None, loop_delay=None):
    """
    Compare a restored state's conditions with the current ones; drop what no longer holds.

    Parameters
    ----------
    learner : wirebonder_ff.core.learning.FeedforwardLearner
        A learner after ``restore`` (its ``learned_under`` is the stored context).
    sample_time, gains, task_id, loop_delay
        The current conditions known now (see :func:`learning_context`); those
        left None are not compared (the own nominal model always is).

    Returns
    -------
    list of str
        One line per difference and per dropped or kept item; empty when the state
        was learned under the current conditions (or there is nothing learned).

    """
    stored = learner.learned_under
    learned = [item for item in DEPENDS if _has(learner, item)]
    if not learned:
        return []
    if stored is None:
        return ['the state file does not say under which servo rate, model, feedback '
                'and task it was learned: kept unchecked']
    current = learning_context(learner.nominal_model, sample_time, gains, task_id, loop_delay)
    diffs = differences(stored, current)
    learner.learned_under = {**stored, **current}  # what is kept holds under these
    if not diffs:
        return []
    lines = [f'learned under {k} {old!r}, now {new!r}' for k, (old, new) in diffs.items()]
    for item in learned:
        why = [k for k in DEPENDS[item] if k in diffs]
        if why:
            _drop(learner, item)
            lines.append(f'{item}: dropped (depends on {", ".join(why)})')
        else:
            lines.append(f'{item}: kept (physical: does not depend on '
                         f'{", ".join(sorted(diffs))})')
    return lines
