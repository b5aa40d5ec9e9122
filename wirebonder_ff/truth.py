"""
What ``reproduce`` reads of the simulated truth: to report errors and draw it, nothing more.

The learner never sees these: :func:`plant_summary` (results.json ``plant``,
``model`` and ``truth``), :func:`noise_floor_rms` (the noise floor of NOILC, a
property of the simulated machine) and :func:`truth_frf` (the linear part of the
truth at given frequencies, for the identification's Bode figure).
"""

import numpy as np

from .core.config import Config
from .core.feedforward import FeedforwardSpec
from .core.nominal import discrete_frequency_response
from .core.plant import discrete_model
from .core.simulated_backend import SimulationBackend

__all__ = ['FLOOR_SEED_OFFSET', 'noise_floor_rms', 'plant_summary', 'truth_frf']

#: Seed offset of the noise-floor loop (independent of the trials' noise).
FLOOR_SEED_OFFSET = 1000


def noise_floor_rms(config, samples):
    """
    Measure the rms of the noise-induced error ``S v`` of the simulated machine.

    A fresh closed loop with the same plant and controller but an independent noise
    seed (``seed + 1000``) runs ``r = 0``, ``f = 0`` for ``samples`` samples; its
    error is ``-S v`` plus the encoder quantisation. This is a property of the
    simulated machine, computed by the core in every mode. The plant is its linear
    part (:func:`wirebonder_ff.core.plant.linear_part`: flexible mode, current loop,
    delay and saturation as they are, Coulomb friction and force ripple off), so
    ``S`` is the sensitivity of the linearised truth.

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        The configuration.
    samples : int
        Trial length N [samples] (that of the training task).

    Returns
    -------
    float
        Rms of the noise-induced error [m].

    """
    values = {node: dict(params) for node, params in config.values.items()}
    values['plant_simulator']['seed'] = config.plant.seed + FLOOR_SEED_OFFSET
    # The linear part of the truth (core.plant.linear_part): no friction, no ripple.
    values['plant_simulator']['friction.coulomb'] = 0.0
    values['plant_simulator']['force_ripple.amplitude'] = 0.0
    backend = SimulationBackend(Config(values))
    return backend.loop.run(np.zeros(int(samples)), FeedforwardSpec('none')).rms_error


def plant_summary(config):
    """
    Return the simulated truth, the nominal model and the true parameters.

    ``plant`` lists every physical parameter of the simulated machine, those
    outside the learner's model class under their ``plant_simulator`` parameter
    names (``saturation.shape``, ``friction.coulomb``, ...), and the sub-steps per
    sample of its integration (1: exact ZOH only).
    """
    p, m = config.plant, config.nominal_model
    plant = {'mass': p.mass, 'kf': p.motor_constant, 'damping': p.damping, 'i_max': p.i_max,
             'noise_std': p.noise_std, 'encoder_resolution': p.encoder_resolution,
             'servo_rate_hz': p.servo_rate_hz, 'seed': p.seed,
             'flex_frequency_hz': p.flex_frequency_hz, 'flex_damping': p.flex_damping,
             # Physics outside the model class, keyed by the plant_simulator parameters.
             'saturation.shape': p.saturation_shape,
             'saturation.table_current': list(p.table_current),
             'saturation.table_force': list(p.table_force),
             'friction.coulomb': p.friction_coulomb,
             'friction.smoothing_velocity': p.friction_smoothing_velocity,
             'force_ripple.amplitude': p.ripple_amplitude,
             'force_ripple.period': p.ripple_period, 'force_ripple.phase': p.ripple_phase,
             'current_loop.bandwidth_hz': p.current_loop_bandwidth_hz,
             'delay_samples': p.delay_samples, 'integration_substeps': p.substeps}
    model = {'mass': m.mass, 'kf': m.motor_constant, 'damping': m.damping}
    truth = {'theta1': p.damping / p.motor_constant, 'theta2': p.mass / p.motor_constant,
             'phi': p.i_max}
    return plant, model, truth


def truth_frf(config, frequencies_hz):
    """
    FRF of the simulated truth's linear model (rigid body, flexible mode, delay) [m/A].

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        The configuration.
    frequencies_hz : numpy.ndarray
        Frequencies [Hz].

    Returns
    -------
    numpy.ndarray
        Complex response from the command to the encoder.

    """
    p = config.plant
    return discrete_frequency_response(discrete_model(p), frequencies_hz, p.sample_time)
