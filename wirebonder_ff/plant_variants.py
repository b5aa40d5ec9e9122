"""
Named test plants that deviate from the learner's model class.

Each :class:`PlantVariant` is a set of ``plant_simulator`` parameter overrides
(and, where the nominal model is told the same deviation, the matching
``ilc_learner`` ``model.*`` overrides) on top of a base configuration. Together
they cover the ranges the method must hold for (issue 10), each deviation alone
and all combined:

- mass and Kf +-30 % of the default config (nominal model told the same, keeping
  its default 3 % mismatch: ``model.mass = 0.93 / 0.9 x mass``, ``model.motor_constant
  = 14.6 / 15 x Kf``);
- saturation depth, peak NOILC current / i_max, up to 0.75 (the default task needs
  ``x = g(u) ~ 4.78 A`` at its peak; ``i_max = 7.5 A`` makes ``u / i_max = 0.75``
  for it, the default 10 A gives 0.52);
- one flexible mode at 300-800 Hz with damping 0.01-0.05 (not in the nominal model);
- algebraic and tabulated saturation (same slope at zero, another shape);
- Coulomb friction 1-5 % of the peak motor force (``Kf x g(5.2 A) ~ 72 N`` on the
  default task: 0.72 N .. 3.6 N);
- force ripple 2-5 % over a 20-40 mm period;
- a current loop of 1-3 kHz; 0-2 samples of transport delay;
- ``combined``: all of them at once, at middle values, the saturation depth 0.70 (the
  heavier, weaker stage needs x ~ 6.6 A at its peak: algebraic i_max 11.5 A);
  ``combined_deep`` the same with i_max 8.5 A, depth 1.1: beyond the ranges (the
  variant of sessions 3-4, kept to show where the method stops).

``config_for(variant)`` returns the validated :class:`~wirebonder_ff.core.config.Config`.
"""

from dataclasses import dataclass, field
import math

from .core.config import config_from_dict

__all__ = ['PlantVariant', 'VARIANTS', 'FRICTION_VARIANTS', 'variant', 'variant_names',
           'config_for', 'PEAK_MOTOR_FORCE']

#: Peak motor force of the default config on its training task [N]: Kf g(5.2 A).
PEAK_MOTOR_FORCE = 15.0 * 10.0 * math.tanh(0.52)

_M, _KF = 0.9, 15.0  # default truth
_M_HAT, _KF_HAT = 0.93, 14.6  # default nominal model


@dataclass(frozen=True)
class PlantVariant:
    """
    One deviating test plant.

    Attributes
    ----------
    name : str
        Identifier (``--only NAME`` of ``scripts/plant_study.py``).
    description : str
        What deviates, with the numbers.
    plant : dict
        ``plant_simulator`` parameter overrides.
    learner : dict
        ``ilc_learner`` parameter overrides (the nominal model told the same).

    """

    name: str
    description: str
    plant: dict = field(default_factory=dict)
    learner: dict = field(default_factory=dict)


def _scaled(name, mass_factor, kf_factor, description):
    """Return a variant with mass and Kf scaled, the nominal model told the same."""
    return PlantVariant(
        name, description,
        plant={'mass': _M * mass_factor, 'motor_constant': _KF * kf_factor},
        learner={'model.mass': _M_HAT * mass_factor,
                 'model.motor_constant': _KF_HAT * kf_factor})


def _combined(i_max):
    """Return the plant overrides of every deviation at once, saturation ``i_max`` [A]."""
    return {'mass': _M * 1.15, 'motor_constant': _KF * 0.9, 'i_max': i_max,
            'saturation.shape': 'algebraic', 'flex_frequency_hz': 500.0,
            'flex_damping': 0.02, **_friction(0.03), 'force_ripple.amplitude': 0.03,
            'force_ripple.period': 0.03, 'current_loop.bandwidth_hz': 2000.0,
            'delay_samples': 1}


def _friction(fraction):
    return {'friction.coulomb': round(fraction * PEAK_MOTOR_FORCE, 4),
            'friction.smoothing_velocity': 1e-3}


#: A measured-looking saturation curve: slope 0.99 A/A at 0, a softer knee than the
#: tanh of i_max = 10 A and a slower approach to about 10 A.
TABLE_CURRENT = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0]
TABLE_FORCE = [0.0, 1.98, 3.86, 5.52, 6.86, 7.86, 8.56, 9.22, 9.74]

VARIANTS = (
    PlantVariant('default', "the default config (the learner's model class)"),
    _scaled('mass_plus30', 1.3, 1.0, 'mass +30 % (1.17 kg), nominal model told the same'),
    _scaled('mass_minus30', 0.7, 1.0, 'mass -30 % (0.63 kg), nominal model told the same'),
    _scaled('kf_plus30', 1.0, 1.3, 'Kf +30 % (19.5 N/A), nominal model told the same'),
    _scaled('kf_minus30', 1.0, 0.7, 'Kf -30 % (10.5 N/A), nominal model told the same'),
    _scaled('heavy_weak', 1.3, 0.9, "mass +30 %, Kf -10 % (the issue's example), nominal "
            'model told the same'),
    PlantVariant('saturation_deep', 'i_max 7.5 A: peak NOILC current / i_max about 0.75',
                 plant={'i_max': 7.5}),
    PlantVariant('flex_300', 'flexible mode 300 Hz, damping 0.01 (not in the model)',
                 plant={'flex_frequency_hz': 300.0, 'flex_damping': 0.01}),
    PlantVariant('flex_550', 'flexible mode 550 Hz, damping 0.03 (not in the model)',
                 plant={'flex_frequency_hz': 550.0, 'flex_damping': 0.03}),
    PlantVariant('flex_800', 'flexible mode 800 Hz, damping 0.05 (not in the model)',
                 plant={'flex_frequency_hz': 800.0, 'flex_damping': 0.05}),
    PlantVariant('saturation_algebraic', 'algebraic saturation u / sqrt(1 + (u / 10 A)^2)',
                 plant={'saturation.shape': 'algebraic'}),
    PlantVariant('saturation_table', 'tabulated (measured-like) saturation curve',
                 plant={'saturation.shape': 'table', 'saturation.table_current':
                        TABLE_CURRENT, 'saturation.table_force': TABLE_FORCE}),
    PlantVariant('friction_1pct', 'Coulomb friction 1 % of the peak motor force (0.72 N)',
                 plant=_friction(0.01)),
    PlantVariant('friction_5pct', 'Coulomb friction 5 % of the peak motor force (3.6 N)',
                 plant=_friction(0.05)),
    PlantVariant('ripple_2pct_20mm', 'force ripple 2 % over a 20 mm period',
                 plant={'force_ripple.amplitude': 0.02, 'force_ripple.period': 0.02}),
    PlantVariant('ripple_5pct_40mm', 'force ripple 5 % over a 40 mm period',
                 plant={'force_ripple.amplitude': 0.05, 'force_ripple.period': 0.04}),
    PlantVariant('current_loop_1khz', 'first-order current loop of 1 kHz',
                 plant={'current_loop.bandwidth_hz': 1000.0}),
    PlantVariant('current_loop_3khz', 'first-order current loop of 3 kHz',
                 plant={'current_loop.bandwidth_hz': 3000.0}),
    PlantVariant('delay_1', 'one sample of transport delay', plant={'delay_samples': 1}),
    PlantVariant('delay_2', 'two samples of transport delay', plant={'delay_samples': 2}),
    PlantVariant(
        'combined', 'mass +15 %, Kf -10 % (model told), i_max 11.5 A algebraic (depth 0.70), '
        'flex 500 Hz damping 0.02, friction 3 %, ripple 3 % over 30 mm, current loop 2 kHz, '
        '1 sample delay', plant=_combined(11.5),
        learner={'model.mass': _M_HAT * 1.15, 'model.motor_constant': _KF_HAT * 0.9}),
    PlantVariant(
        'combined_deep', 'combined with i_max 8.5 A: depth 1.1, beyond the 0.75 of the ranges',
        plant=_combined(8.5),
        learner={'model.mass': _M_HAT * 1.15, 'model.motor_constant': _KF_HAT * 0.9}),
)


def _friction_with(name, fraction, description, learner=None, **plant):
    values = dict(_friction(fraction))
    values.update(plant)
    return PlantVariant(name, description, plant=values, learner=learner or {})


#: Coulomb friction far from the catalogue's two levels and with one other deviation each
#: (``scripts/model_study.py --friction``): where the simulated inverse holds and where not.
FRICTION_VARIANTS = (
    _friction_with('friction_0p5pct', 0.005, 'Coulomb friction 0.5 %'),
    _friction_with('friction_10pct', 0.10, 'Coulomb friction 10 %'),
    _friction_with('friction_5pct_vs_0p3mm', 0.05, 'friction 5 %, smoothing 0.3 mm/s',
                   **{'friction.smoothing_velocity': 3e-4}),
    _friction_with('friction_5pct_vs_3mm', 0.05, 'friction 5 %, smoothing 3 mm/s',
                   **{'friction.smoothing_velocity': 3e-3}),
    _friction_with('friction_3pct_heavy', 0.03, 'friction 3 %, mass +30 % (model told)',
                   learner={'model.mass': _M_HAT * 1.3}, mass=_M * 1.3),
    _friction_with('friction_3pct_algebraic', 0.03, 'friction 3 %, algebraic saturation',
                   **{'saturation.shape': 'algebraic'}),
    _friction_with('friction_3pct_flex_550', 0.03, 'friction 3 %, flexible mode 550 Hz',
                   flex_frequency_hz=550.0, flex_damping=0.03),
    _friction_with('friction_3pct_delay_1', 0.03, 'friction 3 %, one sample of drive delay',
                   delay_samples=1),
    _friction_with('friction_3pct_current_loop_1khz', 0.03, 'friction 3 %, current loop 1 kHz',
                   **{'current_loop.bandwidth_hz': 1000.0}),
    _friction_with('friction_3pct_current_loop_2khz', 0.03, 'friction 3 %, current loop 2 kHz',
                   **{'current_loop.bandwidth_hz': 2000.0}),
    _friction_with('friction_3pct_current_loop_3khz', 0.03, 'friction 3 %, current loop 3 kHz',
                   **{'current_loop.bandwidth_hz': 3000.0}),
    _friction_with('friction_3pct_ripple_2pct_40mm', 0.03, 'friction 3 %, ripple 2 % / 40 mm',
                   **{'force_ripple.amplitude': 0.02, 'force_ripple.period': 0.04}),
)


def variant_names():
    """Return the names of :data:`VARIANTS` in order."""
    return [v.name for v in VARIANTS]


def variant(name):
    """Return the variant called ``name`` (or of :data:`FRICTION_VARIANTS`); ``KeyError``."""
    for v in VARIANTS + FRICTION_VARIANTS:
        if v.name == name:
            return v
    raise KeyError(f'no plant variant {name!r} (known: {", ".join(variant_names())})')


def config_for(plant_variant, base=None, controller=None):
    """
    Return the validated configuration of a variant.

    Parameters
    ----------
    plant_variant : PlantVariant or str
        The variant or its name.
    base : dict, optional
        A parsed configuration (``{node: {'ros__parameters': {...}}}``) the
        overrides are applied to; default the parameter table's defaults.
    controller : dict, optional
        Extra ``controller`` overrides (e.g. a wider ``error_limit``).

    Returns
    -------
    wirebonder_ff.core.config.Config
        The configuration.

    """
    v = variant(plant_variant) if isinstance(plant_variant, str) else plant_variant
    data = {node: {'ros__parameters': dict((block or {}).get('ros__parameters') or {})}
            for node, block in (base or {}).items()}
    for node, overrides in (('plant_simulator', v.plant), ('ilc_learner', v.learner),
                            ('controller', controller or {})):
        if overrides:
            data.setdefault(node, {'ros__parameters': {}})['ros__parameters'].update(overrides)
    return config_from_dict(data, f'plant variant {v.name}')
