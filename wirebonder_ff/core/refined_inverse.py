"""
The simulated inverse refined by NOILC on its own model plant: exact where first order is not.

:func:`~wirebonder_ff.core.simulated_inverse.simulated_inverse` treats a
current-loop lag and a flexible mode (the ``jerk`` / ``snap`` gains) to first
order: it runs the rigid body with friction along the pre-filtered reference
``r + c1 r' + c2 r''``, which commutes the lag through the friction and the
ripple and ignores what the mode and the lag do within a sample. On a plant with
a 2 kHz current loop, a 500 Hz mode, friction and ripple at once (the combined
plant of ``plant_variants``) that leaves 3.7 x the noise floor on new tasks even
with the truth's parameters.

:func:`refined_inverse` starts from that feedforward, ``f_0 = h(x)``, and runs
NOILC trials *on the model*: the closed loop of the controller's PID and the
model plant of the fitted parameters
(:class:`~wirebonder_ff.core.closed_loop_model.ClosedLoopModel`, the plant the
output-error fit identified, noise-free), on the task's own reference. Each
update is the learner's time-varying NOILC step
(:class:`~wirebonder_ff.core.friction.FrictionNoilc`: the linear part of the
model plant with the friction's damping along the model's own trajectory and the
saturation's slope at the model's commands), and a step that does not lower the
model's tracking error is halved (up to :data:`BACKTRACK` times; then it stops).
What the model predicts, it tracks: the refined f is the model plant's inverse to
within the update's weight ``REFINE_WF_RELATIVE``, whatever the order of its
dynamics.

It costs ``iterations`` closed-loop simulations of the model plant plus one
more per halving (0.1-0.3 s each for a single move with friction and ripple,
a Python loop), so it runs where the task is loaded, never in the servo loop
(the controller computes it off its servo thread, see ``nodes/controller.py``).

Arrays: signals are 1-D over the trial's samples.
"""

from dataclasses import dataclass, field, replace
import math

import numpy as np

from .closed_loop_model import ClosedLoopModel
from .feedforward import MAX_REFINE_ITERATIONS
from .friction import FrictionEstimate, FrictionNoilc
from .noilc import NoilcSolver
from .nominal import NominalModel
from .sensitivity import ProcessSensitivity

__all__ = ['REFINE_WF_RELATIVE', 'REFINE_TOLERANCE', 'BACKTRACK', 'REFINE_ITERATIONS',
           'refines', 'Refinement', 'refine_feedforward', 'refined_inverse']

#: Relative weight of ||f||^2 in the NOILC updates on the model (as ``ilc.wf_relative``):
#: the model has no noise, but its updates are linearised (friction, saturation), and
#: the weight keeps them from chasing what the linearisation gets wrong.
REFINE_WF_RELATIVE = 1e-6

#: The model's tracking error rms [m] below which no further update is made.
REFINE_TOLERANCE = 1e-11

#: Halvings of a step that does not lower the model's tracking error rms.
BACKTRACK = 3

#: NOILC iterations on the model a fitted simulated inverse is applied with, where its
#: first-order treatment is approximate (:func:`refines`; ``feedforward.refine_iterations``
#: of the fit's feedforward): on the combined plant the model's error falls from 1.8-6.3 x
#: the noise floor to 0.1-0.3 x in 8, and the stage's from 4.0 x to 1.46 x.
REFINE_ITERATIONS = 8

#: Relative step of the saturation slope's central difference [-].
_SLOPE_STEP = 1e-6


@dataclass
class Refinement:
    """
    What :func:`refined_inverse` did.

    Attributes
    ----------
    model_rms : list of float
        The model loop's tracking error rms [m] of f_0 and of every accepted step
        (empty without a model plant).
    halvings : int
        Steps halved in all.
    stopped : str
        Why it ended: ``iterations``, ``tolerance``, ``no descent``; ``no model
        loop (...)`` when the feedback does not stabilise the model plant, ``no
        model plant (...)`` for gains no model plant has (``model_rms`` empty):
        the first order is returned.

    """

    model_rms: list = field(default_factory=list)
    halvings: int = 0
    stopped: str = 'iterations'


def _rms(e):
    return float(np.sqrt(np.mean(e * e)))


def _slope(saturation, u):
    """Return ``d g / d u`` of the model's saturation at the commands u [-]."""
    step = _SLOPE_STEP * max(float(np.max(np.abs(u))), 1.0)
    return (saturation(u + step) - saturation(u - step)) / (2.0 * step)


def refines(bases, current_lag=0.0):
    """
    Tell whether a fitted simulated inverse of these bases is refined on its model.

    Its output dynamics, a lag or a mode (``jerk``, ``snap``, a ``current_lag``),
    the simulated inverse treats to first order. The rigid body with friction
    alone it inverts exactly at the samples (the deadbeat), so refining that would
    cost a simulation and change nothing. Its ripple it treats to first order too,
    but what that leaves on a stage with friction is a stop a few 1e-8 m off in
    the dwells, held there by the friction at rest, which no linearised update
    moves (friction 5 % with a 3 % ripple: no step lowered the model's error,
    ``test/test_core_refined_inverse.py``): not refined either.

    Parameters
    ----------
    bases : sequence of str
        The model's bases.
    current_lag : float
        Its lag [s].

    Returns
    -------
    bool

    """
    return current_lag > 0.0 or any(b in ('jerk', 'snap') for b in bases)


def refine_feedforward(spec, f0, r, sample_time, gains, delay_samples, u_max=math.inf):
    """
    Refine the first-order feedforward of a simulated-inverse FeedforwardSpec.

    Parameters
    ----------
    spec : wirebonder_ff.core.feedforward.FeedforwardSpec
        Inverse ``simulated``, mode ``linear`` or ``wiener``; its
        ``refine_iterations``, ``current_lag`` and ``preview_samples`` (the
        model's drive delay) are used.
    f0 : numpy.ndarray
        Its first-order feedforward [A] (``refine_iterations`` 0).
    r : numpy.ndarray
        The task's reference (not previewed) [m].
    sample_time : float
        Ts [s].
    gains : wirebonder_ff.core.feedback.PidGains
        The loop's feedback gains.
    delay_samples : int
        The loop delay d [samples].
    u_max : float
        The loop's current limit [A].

    Returns
    -------
    tuple
        ``(f, Refinement)`` of :func:`refined_inverse`.

    """
    linear = spec.mode == 'linear'
    model = {'theta': spec.theta, 'bases': spec.bases,
             'coulomb_velocity': spec.coulomb_velocity,
             'phi': None if linear else spec.phi,
             'nonlinearity': 'identity' if linear else spec.nonlinearity,
             'ripple_period': spec.ripple_period, 'current_lag': spec.current_lag}
    return refined_inverse(f0, r, sample_time, model, gains, delay_samples,
                           spec.preview_samples, u_max, spec.refine_iterations)


def refined_inverse(f0, r, sample_time, model, gains, loop_delay, drive_delay=0,
                    u_max=math.inf, iterations=8):
    """
    Refine a simulated inverse's feedforward by NOILC on its model plant.

    Parameters
    ----------
    f0 : numpy.ndarray
        The first-order feedforward ``h(x)`` [A], shape ``(N,)``.
    r : numpy.ndarray
        The task's reference as the controller tracks it (not previewed) [m],
        shape ``(N,)``.
    sample_time : float
        Ts [s].
    model : dict
        The model plant: ``theta``, ``bases``, ``coulomb_velocity``, ``phi``,
        ``nonlinearity``, ``ripple_period``, ``current_lag``, the arguments of
        :meth:`~wirebonder_ff.core.closed_loop_model.ClosedLoopModel.error`.
    gains : wirebonder_ff.core.feedback.PidGains
        The controller's feedback gains.
    loop_delay : int
        ``servo.delay_samples`` [samples].
    drive_delay : int
        The drive's own input delay of the model (``feedforward.preview_samples``)
        [samples].
    u_max : float
        The controller's current limit [A].
    iterations : int
        Most NOILC updates, 0 .. :data:`MAX_REFINE_ITERATIONS` (0: f0 itself).

    Returns
    -------
    f : numpy.ndarray
        The refined feedforward [A], shape ``(N,)``, finite.
    refinement : Refinement
        The model's error per accepted step and why it stopped.

    Raises
    ------
    ValueError
        For a bad argument, or a model plant the core cannot build.

    """
    if isinstance(iterations, bool) or int(iterations) != iterations or \
            not 0 <= iterations <= MAX_REFINE_ITERATIONS:
        raise ValueError(f'iterations = {iterations!r} must be an integer in 0 .. '
                         f'{MAX_REFINE_ITERATIONS}')
    f = np.array(f0, dtype=float)
    # Only the ratios theta are identifiable: a model plant of Kf = 1 is the same loop.
    loop = ClosedLoopModel(r, sample_time, gains, loop_delay, drive_delay, 1.0, u_max)
    if f.shape != loop.reference.shape or not np.all(np.isfinite(f)):
        raise ValueError('f0 must be finite and as long as the reference')
    args = (model['theta'], model['bases'], model['coulomb_velocity'], model['phi'],
            model['nonlinearity'], model['ripple_period'], model['current_lag'])
    out = Refinement()
    try:
        params = loop.plant_parameters(*args)
    except ValueError as err:
        # Gains no model plant has (ILC-BF can move a lag beyond c1, a mode beyond
        # Nyquist): nothing to simulate, the first order stands.
        out.stopped = f'no model plant ({err})'
        return f, out
    if iterations > 0:
        nominal = replace(NominalModel.from_plant_parameters(params),
                          delay_samples=params.delay_samples)
        try:
            solver = NoilcSolver(ProcessSensitivity.from_nominal(nominal, gains, loop_delay),
                                 REFINE_WF_RELATIVE)
        except ValueError as err:
            # The feedback does not stabilise the model plant (e.g. a slow fitted lag):
            # there is no model loop to learn on, and the first order stands.
            out.stopped = f'no model loop ({err})'
            iterations = 0
    e, u = loop.run(f, *args)
    out.model_rms.append(_rms(e))
    if iterations == 0:
        return f, out
    friction = None
    if params.friction_coulomb > 0.0:
        friction = FrictionEstimate(params.friction_coulomb / params.motor_constant,
                                    params.friction_smoothing_velocity,
                                    float(np.max(np.abs(f))), f.size)
    update = FrictionNoilc(nominal, gains, loop_delay, friction, solver)
    saturation = params.saturation
    rel = loop.reference - loop.reference[0]
    for _ in range(int(iterations)):
        if out.model_rms[-1] <= REFINE_TOLERANCE:
            out.stopped = 'tolerance'
            break
        step = update.update(e, f, rel - e, sample_time,
                             input_gain=_slope(saturation, u)).f - f
        for _ in range(BACKTRACK + 1):
            e_try, u_try = loop.run(f + step, *args)
            if _rms(e_try) < out.model_rms[-1]:
                break
            step *= 0.5
            out.halvings += 1
        else:
            out.stopped = 'no descent'
            break
        f = f + step
        e, u = e_try, u_try
        out.model_rms.append(_rms(e))
    return f, out
