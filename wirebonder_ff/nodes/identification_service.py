"""
The ``/ilc_learner/identify`` service: the nominal model identified from the machine.

:func:`identify_call` runs :meth:`FeedforwardLearner.identify
<wirebonder_ff.core.learning.FeedforwardLearner.identify>` through the
controller (its excitation trials go through
:meth:`~wirebonder_ff.nodes.controller_client.ControllerBackend.run_excitation`,
one progress message per trial), then sets the identified model as the
learner's own parameters (``model.mass``, ``model.damping``,
``model.flex_frequency_hz``, ``model.flex_damping``: ``ros2 param get`` shows
them, and the node's ParameterGuard applies them to the learner) and saves the
learned state. A refusal (the data do not support a fit, a parameter out of
range) leaves the learner's model and parameters as they were.
"""

import math

from rclpy.parameter import Parameter

from ..core.frf import IdentificationError
from ..core.learning import LearningError

__all__ = ['identify_call', 'robustness_summary']


class _Progress:
    """A trial backend that reports every excitation trial (other attributes: the backend's)."""

    def __init__(self, backend, report):
        self.__dict__['_backend'] = backend
        self.__dict__['_report'] = report
        self.__dict__['trials'] = 0

    def __getattr__(self, name):
        return getattr(self._backend, name)

    def __setattr__(self, name, value):
        setattr(self._backend, name, value)

    def run_excitation(self, reference, feedforward):
        record = self._backend.run_excitation(reference, feedforward)
        self.__dict__['trials'] += 1
        self._report(self.trials, record)
        return record


def _plain(value):
    """Return a YAML-able copy of a progress field."""
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, 'tolist'):
        return value.tolist() if getattr(value, 'size', 2) <= 16 else f'[{value.size} values]'
    return str(value)


def _parameter(name, value):
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value])
    if isinstance(value, int) and not isinstance(value, bool):  # model.delay_samples
        return Parameter(name, Parameter.Type.INTEGER, value)
    return Parameter(name, Parameter.Type.DOUBLE, float(value))


def _apply_model(node, parameters):
    """
    Set the identified model as the node's own parameters, in one atomic request.

    Returns
    -------
    tuple
        ``(applied, not_declared)``: ``{name: value}`` set, and the names the node
        does not declare (left out).

    Raises
    ------
    LearningError
        If the node refuses them (its on-set check); nothing is applied then.

    """
    declared = {k: v for k, v in parameters.items() if node.has_parameter(k)}
    missing = sorted(set(parameters) - set(declared))
    if not declared:
        return {}, missing
    result = node.set_parameters_atomically([_parameter(k, v) for k, v in declared.items()])
    if not result.successful:
        raise LearningError(f'the identified model was refused as parameters: {result.reason}')
    applied = {k: node.get_parameter(k).value for k in declared}
    return {k: list(v) if hasattr(v, '__len__') else v for k, v in applied.items()}, missing


def robustness_summary(learner):
    """Return the learner's robust-NOILC summary (``robustness``, if it has one) or None."""
    robustness = getattr(learner, 'robustness', None)
    if robustness is None:
        return None
    if hasattr(robustness, 'as_dict'):
        return robustness.as_dict()
    margin = getattr(robustness, 'margin', robustness)
    try:
        return {'margin': float(margin)}
    except (TypeError, ValueError):
        return {'margin': str(margin)}


def identify_call(node):
    """
    Run the identification for the ``ilc_learner`` node; return the reply fields.

    Parameters
    ----------
    node : wirebonder_ff.nodes.ilc_learner.IlcLearnerNode
        The learner node (``learner``, ``backend``, ``_progress``, ``_save_state``,
        ``_recorded``).

    Returns
    -------
    dict
        ``identification`` (``IdentificationResult.as_dict()``), ``trials``
        (excitation trials run), ``parameters`` (the model parameters set),
        ``not_declared`` (parameters of the result the node does not have),
        ``robustness`` (the robust-NOILC summary, or null).

    Raises
    ------
    LearningError
        The learner cannot identify, the data do not support a fit (the reason of
        :class:`~wirebonder_ff.core.frf.IdentificationError`), or the
        parameters were refused. The learner keeps its previous model.

    """
    learner = node.learner
    if not callable(getattr(learner, 'identify', None)):
        raise LearningError('this learner has no identify (FeedforwardLearner.identify)')
    node.backend.refresh()
    log = node.get_logger()

    def trial_done(j, record):
        log.info(f'identify: excitation trial {j} done, {record.signals.shape[1]} samples, '
                 f'rms error {record.rms_error:.4g} m')
        node._progress('identify', trial=j, samples=int(record.signals.shape[1]),
                       rms_error=float(record.rms_error),
                       aborted=bool(record.meta.get('aborted', False)))

    def progress(*args, **fields):
        text = ' '.join(str(a) for a in args if not hasattr(a, 'signals'))
        log.info(f'identify: {text} {fields}'.rstrip())
        fields = {k: _plain(v) for k, v in fields.items() if k != 'what'}
        node._progress('identify', **{'step': text, **fields})

    with node._recorded('identify') as backend:
        counted = _Progress(backend, trial_done)
        try:
            result = learner.identify(counted, progress=progress)
        except IdentificationError as err:
            raise LearningError(f'identification refused: {err}') from None
    try:
        applied, missing = _apply_model(node, result.as_parameters())
    except LearningError:
        learner.apply_parameters(node.values)  # back to the model of the parameters
        raise
    node._save_state()
    return {'identification': result.as_dict(), 'trials': counted.trials,
            'parameters': applied, 'not_declared': missing,
            'robustness': robustness_summary(learner)}
