"""Tustin PID: discretisation, sample-by-sample filter, loop-shaping design, validation."""

import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.signal import cont2discrete, lfilter

from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import (design_pid, DiscreteFeedback, pid_transfer_function,
                                         PidGains)

DEFAULT = design_pid(0.9, 15.0, 60.0)

GAINS = [
    DEFAULT,
    PidGains(kp=DEFAULT.kp, ki=0.0, kd=DEFAULT.kd, tau=DEFAULT.tau),
    PidGains(kp=500.0, ki=2e4, kd=0.0, tau=0.0),
    PidGains(kp=500.0, ki=2e4, kd=0.0, tau=1e-3),
    PidGains(kp=800.0, ki=0.0, kd=0.0, tau=0.0),
    PidGains(kp=0.0, ki=0.0, kd=3.0, tau=2e-4),
]


def continuous_pid(gains):
    """``kp + ki/s + kd s/(tau s + 1)`` as (num, den) in s, built by polynomial sums."""
    kp, ki, kd, tau = gains.kp, gains.ki, gains.kd, gains.tau
    filt = np.array([tau, 1.0])                           # tau s + 1
    if ki > 0.0:
        den = np.polymul([1.0, 0.0], filt)                # s (tau s + 1)
        num = np.polyadd(np.polyadd(kp * den, ki * filt), kd * np.array([1.0, 0.0, 0.0]))
    else:
        den = filt
        num = np.polyadd(kp * filt, kd * np.array([1.0, 0.0]))
    return num, den


def pid_response(gains, s):
    """Continuous PID frequency response at complex s."""
    return gains.kp + gains.ki / s + gains.kd * s / (gains.tau * s + 1.0)


def discrete_response(b, a, z):
    zi = 1.0 / z
    return np.polyval(b[::-1], zi) / np.polyval(a[::-1], zi)


# scipy's bilinear transform warns about the (exact) leading zero of a PI numerator.
@pytest.mark.filterwarnings('ignore:Badly conditioned filter coefficients')
@pytest.mark.parametrize('gains', GAINS)
@pytest.mark.parametrize('ts', [1e-3, 5e-4, 1e-4])
def test_pid_transfer_function_is_tustin(gains, ts):
    b, a = pid_transfer_function(gains, ts)
    assert a[0] == 1.0
    # 1) Definition of Tustin: C_d(z) = C(s = 2/Ts (z - 1)/(z + 1)) on the unit circle.
    w = np.linspace(0.01, 0.99, 60) * math.pi / ts
    z = np.exp(1j * w * ts)
    s_tustin = 2.0 / ts * (z - 1.0) / (z + 1.0)
    assert_allclose(discrete_response(b, a, z), pid_response(gains, s_tustin), rtol=1e-9)
    # 2) scipy's bilinear discretisation of the continuous transfer function.
    num, den = continuous_pid(gains)
    while den[0] == 0.0:
        num, den = num[1:], den[1:]
    if len(den) > 1:
        b_ref, a_ref, _ = cont2discrete((num, den), ts, method='bilinear')
        b_ref = np.atleast_1d(np.squeeze(b_ref))
        a_ref = np.asarray(a_ref, dtype=float)
        b_ref, a_ref = b_ref / a_ref[0], a_ref / a_ref[0]
        n = max(len(b), len(b_ref))
        assert_allclose(np.pad(b, (0, n - len(b))), np.pad(b_ref, (0, n - len(b_ref))),
                        rtol=1e-10, atol=1e-12 * np.max(np.abs(b_ref)))
        assert_allclose(a, a_ref[:len(a)], rtol=1e-12, atol=1e-14)


def test_pure_proportional_is_a_static_gain():
    b, a = pid_transfer_function(PidGains(kp=800.0, ki=0.0, kd=0.0, tau=0.0), 5e-4)
    assert_allclose(b, [800.0])
    assert_allclose(a, [1.0])


@pytest.mark.parametrize('gains', GAINS)
def test_discrete_feedback_update_equals_lfilter(gains):
    ts = 5e-4
    rng = np.random.default_rng(11)
    e = rng.standard_normal(3000) * 1e-4
    e[1000:1200] = 0.0
    fb = DiscreteFeedback.from_gains(gains, ts)
    u = np.array([fb.update(float(ek)) for ek in e])
    b, a = pid_transfer_function(gains, ts)
    assert_allclose(u, lfilter(b, a, e), rtol=1e-10, atol=1e-12 * np.max(np.abs(u)))


@pytest.mark.parametrize('b,a', [
    ([1.0, -0.5], [1.0, -0.9]),
    ([0.3], [2.0, -1.0, 0.3]),            # numerator shorter, a[0] != 1
    ([0.2, 0.1, -0.05, 0.01], [1.0, -0.4]),  # denominator shorter
    ([5.0], [1.0]),
])
def test_discrete_feedback_arbitrary_filters(b, a):
    e = np.sin(np.arange(500) / 7.0) + 0.1 * np.cos(np.arange(500) / 1.3)
    fb = DiscreteFeedback(b, a)
    u = np.array([fb.update(float(ek)) for ek in e])
    assert_allclose(u, lfilter(b, a, e), rtol=1e-11, atol=1e-13)


def test_discrete_feedback_state_and_reset():
    fb = DiscreteFeedback.from_gains(DEFAULT, 5e-4)
    for ek in (1e-4, -2e-4, 3e-5):
        fb.update(ek)
    saved = fb.state
    u1 = [fb.update(1e-5) for _ in range(5)]
    fb.state = saved
    assert [fb.update(1e-5) for _ in range(5)] == u1
    fb.reset()
    assert fb.state == [0.0] * len(saved)
    fresh = DiscreteFeedback.from_gains(DEFAULT, 5e-4)
    assert fb.update(2e-4) == fresh.update(2e-4)
    with pytest.raises(ValueError, match='state'):
        fb.state = [0.0]
    with pytest.raises(ValueError, match='state'):
        fb.state = [math.nan] * len(saved)
    with pytest.raises(ValueError, match='a\\[0\\]'):
        DiscreteFeedback([1.0], [0.0, 1.0])


@pytest.mark.parametrize('mass,kf,bandwidth', [(0.9, 15.0, 60.0), (0.2, 5.0, 150.0),
                                               (4.0, 40.0, 25.0)])
@pytest.mark.parametrize('ratio', [2.0, 3.0, 4.0])
def test_design_pid_crossover_and_phase_margin(mass, kf, bandwidth, ratio):
    gains = design_pid(mass, kf, bandwidth, ratio=ratio, integral_fraction=0.1)
    wc = 2.0 * math.pi * bandwidth
    s = 1j * wc
    loop = kf / (mass * s ** 2) * pid_response(gains, s)
    assert abs(loop) == pytest.approx(1.0, rel=0.03)
    # The actual crossover lies within a few % of the target.
    w = wc * np.linspace(0.8, 1.25, 4001)
    mag = np.abs(kf / (mass * (1j * w) ** 2) * pid_response(gains, 1j * w))
    w_cross = w[np.argmin(np.abs(mag - 1.0))]
    assert w_cross == pytest.approx(wc, rel=0.03)
    # Phase margin: the lead's maximum phase, minus a little lag of the integrator.
    lead = math.degrees(math.asin((ratio ** 2 - 1.0) / (ratio ** 2 + 1.0)))
    margin = 180.0 + math.degrees(np.angle(loop))
    assert lead - 3.0 < margin < lead
    # Without the integrator, |P C| = 1 exactly at wc.
    lead_only = design_pid(mass, kf, bandwidth, ratio=ratio, integral_fraction=0.0)
    loop_lead = kf / (mass * s ** 2) * pid_response(lead_only, s)
    assert abs(loop_lead) == pytest.approx(1.0, rel=1e-12)


def test_default_config_gains_are_the_60_hz_design():
    gains = config_from_dict({}).gains
    ref = design_pid(0.9, 15.0, 60.0)
    for name in ('kp', 'ki', 'kd', 'tau'):
        assert getattr(gains, name) == pytest.approx(getattr(ref, name), rel=1e-6)


@pytest.mark.parametrize('kwargs,match', [
    ({'kp': -1.0, 'ki': 0.0, 'kd': 0.0, 'tau': 0.0}, 'kp'),
    ({'kp': 1.0, 'ki': math.nan, 'kd': 0.0, 'tau': 0.0}, 'ki'),
    ({'kp': 1.0, 'ki': 0.0, 'kd': -0.1, 'tau': 1e-3}, 'kd'),
    ({'kp': 1.0, 'ki': 0.0, 'kd': 0.0, 'tau': math.inf}, 'tau'),
    ({'kp': 1.0, 'ki': 0.0, 'kd': 0.1, 'tau': 0.0}, 'tau must be > 0'),
    ({'kp': 0.0, 'ki': 0.0, 'kd': 0.0, 'tau': 1e-3}, 'at least one'),
])
def test_pid_gains_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PidGains(**kwargs)
