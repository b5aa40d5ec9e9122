"""
Fitted feedforward models as controller feedforward, and back from a state file.

:func:`model_spec` turns a :class:`~wirebonder_ff.core.feedforward_models.ModelFit`
into the :class:`~wirebonder_ff.core.feedforward.FeedforwardSpec` the controller
runs, :func:`controller_parameters` into the ``feedforward.*`` parameters of one
atomic set, :func:`restore_models` rebuilds a
:class:`~wirebonder_ff.core.model_choice.ModelChoice` from
``ModelChoice.as_results()`` (the learner state file, results.json).
"""

from .feedforward import FeedforwardSpec
from .feedforward_models import ModelFit
from .model_choice import ModelChoice
from .refined_inverse import REFINE_ITERATIONS, refines

__all__ = ['model_spec', 'controller_parameters', 'restore_models']


def model_spec(fit, theta=None):
    """
    Return the FeedforwardSpec that runs a fitted model on the controller.

    Parameters
    ----------
    fit : wirebonder_ff.core.feedforward_models.ModelFit
        The model.
    theta : array_like, optional
        Its gains; default the fitted ones.

    Returns
    -------
    FeedforwardSpec
        Mode ``linear`` for the identity (and a mu-family at its linear limit),
        else ``wiener`` with the model's nonlinearity and parameters.

    """
    theta = tuple(float(v) for v in (fit.theta if theta is None else theta))
    common = {'theta': theta, 'bases': fit.spec.bases,
              'coulomb_velocity': fit.coulomb_velocity,
              'preview_samples': int(fit.preview_samples),
              'ripple_period': fit.ripple_period, 'inverse': fit.spec.inverse}
    if fit.spec.simulated:
        common['current_lag'] = fit.current_lag
        if refines(fit.spec.bases, fit.current_lag):
            common['refine_iterations'] = REFINE_ITERATIONS
    params = fit.nonlinearity.parameters()
    name = fit.nonlinearity.name
    if name == 'identity' or (name in ('atanh', 'algebraic') and params['phi'] is None):
        return FeedforwardSpec('linear', **common)
    if name == 'monotone':
        return FeedforwardSpec('wiener', nonlinearity='monotone', knots=tuple(params['knots']),
                               log_slopes=tuple(params['log_slopes']), **common)
    return FeedforwardSpec('wiener', nonlinearity=name, phi=params['phi'], **common)


def controller_parameters(spec):
    """
    Return every ``feedforward.*`` controller parameter of a spec (for one atomic set).

    Parameters
    ----------
    spec : FeedforwardSpec
        Mode ``linear`` or ``wiener``.

    Returns
    -------
    dict
        ``{'feedforward.mode': ..., 'feedforward.theta': [...], ...}``.

    """
    return {'feedforward.mode': spec.mode, 'feedforward.theta': list(spec.theta),
            'feedforward.bases': list(spec.bases),
            'feedforward.nonlinearity': spec.nonlinearity,
            'feedforward.phi': float(spec.phi), 'feedforward.knots': list(spec.knots),
            'feedforward.log_slopes': list(spec.log_slopes),
            'feedforward.coulomb_velocity': float(spec.coulomb_velocity),
            'feedforward.preview_samples': int(spec.preview_samples),
            'feedforward.ripple_period': float(spec.ripple_period),
            'feedforward.inverse': spec.inverse,
            'feedforward.current_lag': float(spec.current_lag),
            'feedforward.refine_iterations': int(spec.refine_iterations)}


def restore_models(data):
    """Rebuild the ModelChoice of a state header (None: an older file, or none)."""
    if not data:
        return None
    fits = {name: ModelFit.from_dict(name, entry) for name, entry in data['models'].items()}
    if data['best_model'] not in fits:
        raise ValueError(f'state: best_model {data["best_model"]!r} is not among the models')
    choice = data.get('model_choice', {})
    return ModelChoice(fits=fits, best=data['best_model'],
                       folds=[tuple(f) for f in choice.get('folds', [])],
                       tie=float(choice.get('tie', 0.0)),
                       criterion=str(choice.get('criterion', '')))
