"""
The driver of ``reproduce --offline``: the core simulation in this process.

:class:`OfflineDriver` implements the driver protocol of
:mod:`wirebonder_ff.reproduce` on a
:class:`~wirebonder_ff.core.simulated_backend.SimulationBackend` and a
:class:`~wirebonder_ff.core.learning.FeedforwardLearner` built from the
configuration's ``ilc_learner`` parameters, as the ``ilc_learner`` node builds
its own (``wirebonder_ff.node_driver.NodeSetDriver`` drives the node set).
"""

from .core.learning import FeedforwardLearner
from .core.learning_machine import identification_reply
from .core.simulated_backend import SimulationBackend

__all__ = ['OfflineDriver']


def _silent(*_args, **_kwargs):
    """Discard a progress message."""


class OfflineDriver:
    """
    The driver protocol on the core simulation, in this process.

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        Plant, controller, task and learner parameters.
    progress : callable, optional
        ``progress(message)`` after every trial.

    """

    mode = 'offline'

    def __init__(self, config, progress=None):
        self.backend = SimulationBackend(config)
        self.learner = FeedforwardLearner.from_parameters(
            config['ilc_learner'], config['controller']['servo_rate_hz'])
        self._progress = progress or _silent

    def set_task(self, task):
        """Select the task of the next trials."""
        self.backend.set_task(task)

    def noilc(self, trials):
        """Run NOILC trials on the current task (see the module docstring)."""
        records = []

        def on_trial(j, rec):
            records.append(rec)
            self._progress(f'  NOILC trial {j + 1}/{trials}: rms error {rec.rms_error:.3e} m')

        rms = self.learner.run_ilc(self.backend, trials, progress=on_trial)
        return {'rms_error': [float(v) for v in rms], 'records': records,
                'feedforward': self.learner.feedforward.copy(),
                'reference': self.learner.reference.copy(),
                **self.learner.learning_models()}

    def fit(self):
        """Fit the Wiener and the linear feedforward on the last NOILC result."""
        wiener = self.learner.fit(self.backend.sample_time, self.backend.gains,
                                  self.backend.delay_samples)
        out = {name: {**fit.as_dict(), 'grid': fit.grid}
               for name, fit in (('wiener', wiener), ('linear', self.learner.linear))}
        out['models'] = self.learner.models.as_results() if self.learner.models else None
        return out

    def ilc_bf(self, mode, trials, model=None):
        """Relearn theta with ILC-BF on the current task (see the module docstring)."""
        what = f'{mode} {model}' if model else mode

        def on_trial(j, theta, rec):
            self._progress(f'  ILC-BF {what} trial {j + 1}/{trials}: theta '
                           f'{[float(f"{t:.6g}") for t in theta]}, rms error '
                           f'{rec.rms_error:.3e} m')

        result = self.learner.run_ilc_bf(self.backend, trials, mode, progress=on_trial,
                                         model=model)
        return {'theta': [float(v) for v in result.theta], 'thetas': result.thetas,
                'rms_error': [float(v) for v in result.rms_error]}

    def identify(self):
        """
        Identify the nominal model from excitation trials; the learner takes it.

        Returns
        -------
        dict
            ``IdentificationResult.as_dict()`` and ``bode`` (the measured FRF,
            its std and the model's FRF at the lines).

        Raises
        ------
        wirebonder_ff.core.frf.IdentificationError
            When the data do not support a fit (``err.frf``: the measured FRF).

        """
        def on_trial(j, rec):
            self._progress(f'  excitation trial {j + 1}/2: {rec.signals.shape[1]} samples, '
                           f'peak u {abs(rec.u).max():.3g} A')

        return identification_reply(self.learner.identify(self.backend, progress=on_trial))

    def trial(self, spec):
        """Run one trial of the current task with feedforward ``spec``."""
        return self.backend.run(spec)

    def close(self):
        """Release nothing: the simulation lives in this process."""
