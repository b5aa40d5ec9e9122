"""
Robustness of NOILC and the Wiener fit: where the method holds and where it stops.

Closed loop through the core simulation (SimulationBackend + FeedforwardLearner) on
a two-move task (30 and 80 m/s^2, 10 mm). Varied: truth mass and motor constant,
saturation depth (i_max), encoder noise and the nominal model's mass error. Where
the method should hold, NOILC reaches 1.5 x the noise floor within 10 trials and
the fit recovers phi within 3 % and theta2 within 1 %. Measured limits (see the
cases below):

- deep saturation (peak x / i_max >~ 0.7): the linear model overestimates the
  local gain (1 - depth^2) and plain NOILC slows down: it needs 10-30 trials; the
  fit is still accurate. NOILC through the slope fitted to every trial
  (``ilc.saturation_model``, default) needs 5 at depth 0.8. When the required
  current exceeds what g(u_max) can give,
  NOILC cannot converge and the fit is biased.
- negligible saturation (peak x / i_max < ~0.01): phi is unidentifiable (large
  std, the fit returns an effectively linear h); theta2 is still exact.
- nominal mass error beyond about +-20 %: plain NOILC (wf_relative 1e-6) needs 12+
  trials from feedback only, with a transient rms growth on the way (9 through the
  slope at -30 %).
- the feedback-only first trial exceeds the default 2 mm error limit when the
  stage needs more than ~0.7 of i_max: the learner refuses to start.

These limits were measured in the loop without loop delay (``servo.delay_samples``
0, the lockstep loop before issue 11) and the cases pin it. At the default d = 1
(measured once, not re-tuned): depth 0.6 already aborts the feedback-only first
trial at 2 mm, model mass -20 % reaches 1.52 x the floor in 10 trials, mass 0.5x
ends 1.1 x above its best trial at the floor (a keep-best event), and the linear
theta2 is no longer monotonic in the depth at depth 0.02; the others hold.
"""

import functools

from fixtures import learning_case
import pytest
from wirebonder_ff.core.learning import LearningError

pytestmark = pytest.mark.slow

NO_LOOP_DELAY = 0  # the loop these limits were measured in (see the module docstring)
WIDE_LIMIT = 0.05  # m: error limit that lets a feedback-only trial in deep saturation run


@functools.lru_cache(maxsize=None)
def case(**kwargs):
    return learning_case(**kwargs, delay_samples=NO_LOOP_DELAY)


def cached(kwargs):
    return case(**kwargs)


HOLDS = {
    'nominal': {},
    'mass_0.5x': {'mass': 0.5},
    'motor_constant_1.5x': {'motor_constant': 1.5},
    'depth_0.2': {'i_max': 24.5},
    'depth_0.35': {'i_max': 14.0},
    'depth_0.6': {'i_max': 8.2},
    'depth_0.02': {'i_max': 200.0},
    'noise_5e-9': {'noise_std': 5e-9},
    'noise_1e-7': {'noise_std': 1e-7},
    'model_mass_-20%': {'mass_error': -0.2},
    'model_mass_+20%': {'mass_error': 0.2},
}


@pytest.mark.parametrize('name', list(HOLDS))
def test_method_holds(name):
    out = cached(HOLDS[name])
    assert out['events'] == []
    assert out['ratio'][-1] <= 1.5, out['ratio']
    # At depth 0.02 phi is 40 x the peak command: atanh(x / phi) differs from x / phi by
    # (x / phi)^2 / 3 < 2e-4, so phi is weakly determined (its own std 1-1.5 %; measured
    # -1.7 % / -3.1 % without / with ilc.noise_gain) and a 5 % error changes f by 1e-5.
    tol = 0.05 if name == 'depth_0.02' else 0.03
    assert out['phi'] == pytest.approx(1.0, abs=tol)
    assert out['theta2'] == pytest.approx(1.0, abs=0.01)
    assert out['clipped'] == 0 and out['saturated'] == 0


def test_noise_free_floor_is_the_encoder_resolution():
    out = cached({'noise_std': 0.0})
    assert out['floor'] == 0.0          # at rest without noise the encoder reads 0
    assert out['rms'][-1] <= 5e-9       # one count of the 5 nm encoder
    assert out['phi'] == pytest.approx(1.0, abs=0.03)
    assert out['theta2'] == pytest.approx(1.0, abs=0.01)


def test_linear_fit_absorbs_the_saturation_into_theta2():
    """The deeper the saturation, the more a linear F overestimates m/Kf."""
    depths = ('depth_0.02', 'depth_0.2', 'depth_0.35', 'nominal', 'depth_0.6')
    lin = [cached(HOLDS[d])['linear_theta2'] for d in depths]
    assert all(a < b for a, b in zip(lin, lin[1:]))
    assert lin[0] == pytest.approx(1.0, abs=1e-3)
    assert lin[-1] > 1.05


def test_deep_saturation_slows_plain_noilc_but_the_fit_holds():
    """Peak x / i_max = 0.8: local plant gain 1 - 0.8^2 = 0.36 of the model's."""
    plain = cached({'i_max': 6.1, 'error_limit': WIDE_LIMIT, 'guard': False, 'trials': 20,
                    'saturation_model': False})
    assert plain['depth'] == pytest.approx(0.8, abs=0.03)
    assert min(plain['ratio'][:10]) > 1.5    # the 10-trial bound does not hold here ...
    assert min(plain['ratio']) <= 1.5        # ... but NOILC converges (13 trials measured)
    # NOILC through the fitted slope (ilc.saturation_model, default) meets it in 5.
    out = cached({'i_max': 6.1, 'error_limit': WIDE_LIMIT, 'guard': False, 'trials': 20})
    assert min(out['ratio'][:5]) <= 1.5 < min(plain['ratio'][:10])
    for res in (plain, out):
        assert res['phi'] == pytest.approx(1.0, abs=0.03)
        assert res['theta2'] == pytest.approx(1.0, abs=0.01)


def test_infeasible_saturation_stalls_noilc_and_biases_the_fit():
    """i_max 4.5 A < the ~4.9 A the 80 m/s^2 move needs: no command can track it."""
    out = cached({'i_max': 4.5, 'error_limit': WIDE_LIMIT})
    assert out['depth'] > 0.98
    assert min(out['ratio']) > 100.0
    assert out['saturated'] > 0 or out['peak_f'] > 12.0   # beyond u_max
    # The fit is biased beyond its targets: plain NOILC theta2 +4.7 %, phi +11 %; with
    # ilc.noise_gain (the stalled error counts as unpredicted, the gain drops) theta2
    # -0.8 %, phi +4.7 %.
    assert abs(out['theta2'] - 1.0) > 0.01 or abs(out['phi'] - 1.0) > 0.03


@pytest.mark.parametrize('i_max', [1e3, 1e4])
def test_negligible_saturation_makes_phi_unidentifiable(i_max):
    out = cached({'i_max': i_max})
    assert out['depth'] < 6e-3
    assert out['ratio'][-1] <= 1.5          # NOILC does not care
    assert out['theta2'] == pytest.approx(1.0, abs=0.01)
    assert out['linear_theta2'] == pytest.approx(1.0, abs=1e-3)
    assert abs(out['phi'] - 1.0) > 0.1     # phi is not recovered ...
    assert out['phi_std'] > 0.05           # ... and the fit says so
    assert out['phi_over_peak'] > 100.0    # h is effectively linear over the data


def test_feedback_only_first_trial_beyond_the_error_limit_is_refused():
    """Depth 0.7: the first NOILC trial (no feedforward) exceeds the 2 mm error limit."""
    with pytest.raises(LearningError, match='aborted'):
        learning_case(i_max=7.0, trials=1, fit=False, delay_samples=NO_LOOP_DELAY,
                      initial='zero')
    # From the nominal model's feedforward (the default) the same plant does not abort.
    out = learning_case(i_max=7.0, trials=1, fit=False, delay_samples=NO_LOOP_DELAY)
    assert out['ratio'][0] < 2e-3 / out['floor']


@pytest.mark.parametrize('mass_error', [-0.3])
def test_large_model_error_slows_noilc(mass_error):
    # From feedback only (from the nominal feedforward it reaches the floor in 10).
    plain = cached({'mass_error': mass_error, 'guard': False, 'trials': 15, 'initial': 'zero',
                    'saturation_model': False})
    assert min(plain['ratio'][:10]) > 1.5
    assert min(plain['ratio']) <= 1.5         # 12 trials measured
    # Through the saturation's slope (depth 0.49) 9 trials (1.43 x).
    out = cached({'mass_error': mass_error, 'guard': False, 'trials': 15, 'initial': 'zero'})
    assert min(out['ratio']) <= 1.5
    for res in (plain, out):
        assert res['phi'] == pytest.approx(1.0, abs=0.03)
        assert res['theta2'] == pytest.approx(1.0, abs=0.01)


def test_divergence_guard_lets_a_converging_noilc_finish():
    """+25 % mass error: with the ramped end window NOILC converges without a rollback."""
    out = learning_case(mass_error=0.25, trials=30, fit=False,
                        delay_samples=NO_LOOP_DELAY)
    assert min(out['ratio'][:11]) <= 1.5
