"""
Hammerstein plant: current saturation followed by rigid-body dynamics.

The simulated machine (paper Fig. 1, eq. 13): the commanded current ``u`` [A]
passes the static magnetic-saturation nonlinearity
``x = g(u) = i_max * tanh(u / i_max)`` and drives the linear dynamics
``P(s) = Kf / (m s^2 + d s)``, optionally in series with one flexible mode
``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` between the moving mass and the encoder.
The input is held over each sample interval (zero-order hold, ZOH) and the
encoder output is disturbed by white noise and quantised.

Physics outside the learner's model class (all off by default; with all of them
off the plant is exactly the one above, computed by the same code):

- transport delay: the drive applies the command of ``delay_samples`` samples
  ago, ``u_applied[k] = u[k - n_d]`` (zero before the first command);
- saturation shape (:mod:`wirebonder_ff.core.saturation`): ``tanh``,
  ``algebraic`` or a measured ``table``;
- current loop: the applied current ``i`` follows the saturated command through
  a first-order lag, ``di/dt = w_c (g(u_applied) - i)``, ``w_c = 2 pi
  current_loop_bandwidth_hz`` (the -3 dB bandwidth);
- force ripple: the motor constant depends on the position p of the mass,
  ``Kf(p) = Kf (1 + a sin(2 pi p / P_r + phase))``;
- Coulomb friction ``F_c tanh(v / v_s)`` (the sign of the velocity, smoothed
  over ``v_s``) on top of the viscous ``d v``.

So the mass obeys ``m dv/dt = Kf(p) i - d v - F_c tanh(v / v_s)`` with
``i = g(u_applied)`` without a current loop. The linear part (rigid body,
flexible mode, current loop) is integrated exactly over each sample (ZOH);
with friction or ripple the state-dependent force is integrated by an
integrating-factor (Lawson) Runge-Kutta scheme of order 4 over ``M`` equal
sub-steps per sample: the propagator of the linear part with the held input is
the exact matrix exponential, only the nonlinear force enters the Runge-Kutta
stages (see :class:`HammersteinPlant`). The parameters are a
:class:`~wirebonder_ff.core.plant_parameters.PlantParameters`.
"""

import dataclasses
import math

import numpy as np
from scipy.linalg import expm
from scipy.signal import cont2discrete

__all__ = [
    'saturation', 'inverse_saturation', 'continuous_model', 'discrete_model', 'linear_part',
    'HammersteinPlant',
]


def saturation(u, i_max):
    """
    Magnetic current saturation ``g(u) = i_max * tanh(u / i_max)`` (paper eq. 13).

    Parameters
    ----------
    u : float or numpy.ndarray
        Commanded current [A].
    i_max : float
        Saturation parameter [A]; ``inf`` gives the identity.

    Returns
    -------
    float or numpy.ndarray
        Force-producing current x [A].

    """
    if math.isinf(i_max):
        return u
    return i_max * np.tanh(np.divide(u, i_max))


def inverse_saturation(x, i_max):
    """
    Inverse ``g^-1(x) = i_max * atanh(x / i_max)`` for ``|x| < i_max``.

    Parameters
    ----------
    x : float or numpy.ndarray
        Force-producing current [A], ``|x| < i_max``.
    i_max : float
        Saturation parameter [A].

    Returns
    -------
    float or numpy.ndarray
        Current command u [A]; NaN outside the domain (no guard here, see
        :func:`wirebonder_ff.core.wiener.wiener_nonlinearity` for the guarded one).

    """
    if math.isinf(i_max):
        return x
    return i_max * np.arctanh(np.divide(x, i_max))


def continuous_model(params):
    """
    Continuous-time state-space model of the linear part P.

    Parameters
    ----------
    params : wirebonder_ff.core.plant_parameters.PlantParameters
        Plant parameters.

    Returns
    -------
    tuple of numpy.ndarray
        ``(A, B, C, D)``; states ``[position, velocity]`` [m, m/s], followed by
        ``[encoder position, its rate]`` when the flexible mode is on, followed by
        the applied current i [A] when the current loop has a finite bandwidth;
        input x [A] (the saturated command); output the encoder position [m].
        Friction, force ripple and the transport delay are not in it (see
        :func:`discrete_model` for the delay).

    """
    m, kf, d = params.mass, params.motor_constant, params.damping
    if params.flex_frequency_hz <= 0.0:
        a = np.array([[0.0, 1.0], [0.0, -d / m]])
        b = np.array([[0.0], [kf / m]])
        c = np.array([[1.0, 0.0]])
    else:
        wn = 2.0 * math.pi * params.flex_frequency_hz
        z = params.flex_damping
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [0.0, -d / m, 0.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0],
                      [wn ** 2, 0.0, -wn ** 2, -2.0 * z * wn]])
        b = np.array([[0.0], [kf / m], [0.0], [0.0]])
        c = np.array([[0.0, 0.0, 1.0, 0.0]])
    if params.current_loop_bandwidth_hz > 0.0:
        wc = 2.0 * math.pi * params.current_loop_bandwidth_hz
        n = a.shape[0]
        a = np.block([[a, b], [np.zeros((1, n)), np.array([[-wc]])]])
        b = np.vstack([np.zeros((n, 1)), [[wc]]])
        c = np.hstack([c, [[0.0]]])
    return a, b, c, np.zeros((1, 1))


def discrete_model(params, delay=True):
    """
    ZOH discretisation of P at the servo rate.

    Parameters
    ----------
    params : wirebonder_ff.core.plant_parameters.PlantParameters
        Plant parameters.
    delay : bool
        Include the transport delay of ``delay_samples`` samples as that many
        shift states after those of :func:`continuous_model` (the last one holds
        the command applied now); with ``False`` the model starts at the applied
        command. Without delay both are the same.

    Returns
    -------
    tuple of numpy.ndarray
        ``(Ad, Bd, Cd, Dd)`` with ``x[k+1] = Ad x[k] + Bd u[k]``, ``y[k] = Cd x[k]``.

    """
    ad, bd, cd, dd, _ = cont2discrete(continuous_model(params), params.sample_time,
                                      method='zoh')
    nd = int(params.delay_samples) if delay else 0
    if nd > 0:
        n = ad.shape[0]
        shift = np.zeros((nd, nd))
        shift[1:, :-1] = np.eye(nd - 1)
        couple = np.zeros((n, nd))
        couple[:, -1:] = bd
        ad = np.block([[ad, couple], [np.zeros((nd, n)), shift]])
        bd = np.vstack([np.zeros((n, 1)), np.eye(nd)[:, :1]])
        cd = np.hstack([cd, np.zeros((1, nd))])
    return ad, bd, cd, dd


def linear_part(params):
    """
    Return the plant without its state-dependent forces (friction and ripple off).

    This is the linearised truth the noise floor ``S v`` is measured on: the rigid
    body, the flexible mode, the current loop, the delay and the saturation (whose
    slope at the origin is the small-signal gain) as they are, the Coulomb friction
    and the force ripple removed (at rest the smoothed friction would act as an
    extra damping ``F_c / v_s`` that a moving stage does not see).

    Parameters
    ----------
    params : wirebonder_ff.core.plant_parameters.PlantParameters
        Plant parameters.

    Returns
    -------
    wirebonder_ff.core.plant_parameters.PlantParameters
        The same parameters with ``friction_coulomb = ripple_amplitude = 0``.

    """
    return dataclasses.replace(params, friction_coulomb=0.0, ripple_amplitude=0.0)


def _floats(matrix):
    """Return a matrix as a tuple of tuples of Python floats (fast scalar loops)."""
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(matrix))


class HammersteinPlant:
    """
    Sample-by-sample simulation of the Hammerstein plant with a noisy encoder.

    The same object serves the offline core and the ``plant_simulator`` node, so
    both draw the same noise for the same seed. ``measurement`` is the encoder
    reading ``y_k`` of the current sample; :meth:`advance` applies the current
    ``u_k`` over one sample interval (ZOH) and takes the reading of ``k + 1``.
    Per sample nothing is allocated: the state is kept in Python floats, the
    noise is drawn in blocks into a preallocated buffer and the delayed commands
    wait in a preallocated ring buffer.

    Integration. Without friction and ripple the state advances by the exact ZOH
    of :func:`discrete_model` (delay excluded, the ring buffer does it). With them,
    over each of the ``M = params.substeps`` sub-steps of length ``h = Ts / M`` the
    state ``z`` (that of :func:`continuous_model` plus the held saturated command
    as a constant state, so the linear part ``dz/dt = L z`` is autonomous) obeys
    ``dz/dt = L z + e_v n(z)`` with ``n = (Kf a sin(2 pi p / P_r) i - F_c tanh(v /
    v_s)) / m``. The integrating-factor Runge-Kutta method of order 4 (Lawson)
    takes, with ``E2 = exp(L h / 2)``, ``E = exp(L h)``::

        n1 = n(z);                  a = E2 (z + h/2 n1 e_v)
        n2 = n(a);                  b = E2 z + h/2 n2 e_v
        n3 = n(b);                  c = E z + h n3 E2 e_v
        n4 = n(c)
        z+ = E z + h/6 (n1 E e_v + 2 (n2 + n3) E2 e_v + n4 e_v)

    exact for the linear part (stiff current loop and flexible mode included),
    fourth order in the nonlinear force.

    Parameters
    ----------
    params : wirebonder_ff.core.plant_parameters.PlantParameters
        Plant parameters (validated on construction).
    noise_block : int
        Number of noise samples drawn at once.
    substeps : int, optional
        Override of ``params.substeps`` (tests of the convergence order).

    """

    def __init__(self, params, noise_block=4096, substeps=None):
        self.params = params
        ad, bd, cd, _ = discrete_model(params, delay=False)
        self._ad = _floats(ad)
        self._bd = tuple(float(v) for v in bd[:, 0])
        braked = dataclasses.replace(params, damping=params.damping + params.brake_damping)
        self._ad_braked = _floats(discrete_model(braked, delay=False)[0])
        self._cd = tuple(float(v) for v in cd[0, :])
        self._n = len(self._bd)
        self._i_max = float(params.i_max)
        self._tanh = params.saturation_shape == 'tanh'
        self._saturation = params.saturation
        self._lag = params.current_loop_bandwidth_hz > 0.0
        self._delay = [0.0] * int(params.delay_samples)
        self._delay_index = 0
        self._nonlinear = params.nonlinear_dynamics
        self.substeps = 1
        if self._nonlinear:
            self._setup_nonlinear(params, braked, substeps or params.substeps)
        self._q = float(params.encoder_resolution)
        self._noise_std = float(params.noise_std)
        self._rng = np.random.default_rng(params.seed)
        self._noise = np.empty(int(noise_block))
        self._noise_index = len(self._noise)
        self.state = [0.0] * self._n
        self.sample = 0
        self.nonfinite_commands = 0
        self.measurement = self._measure()

    def _setup_nonlinear(self, params, braked, substeps):
        """Precompute the sub-step propagators of the Lawson scheme."""
        self.substeps = int(substeps)
        h = params.sample_time / self.substeps
        self._h = h
        n = self._n
        # Force index: the lag state, or the held command (last state) without a lag.
        self._i_index = n - 1 if self._lag else n
        # Rows the force depends on (position, velocity, current): only these are
        # needed in the stages; the others (flexible mode) only in the result.
        self._stage_rows = (0, 1, n - 1) if self._lag else (0, 1)
        props = []
        for p in (params, braked):
            a, b, _, _ = continuous_model(p)
            lz = np.zeros((n + 1, n + 1))  # held command as a constant last state
            lz[:n, :n] = a
            lz[:n, n:] = b
            e1, e2 = expm(lz * h), expm(lz * (0.5 * h))
            # Rows as (column, value) pairs without the zeros, for the scalar loops.
            sparse = [tuple(tuple((j, float(v)) for j, v in enumerate(row) if v != 0.0)
                            for row in e) for e in (e1, e2)]
            props.append((sparse[0], sparse[1], tuple(float(v) for v in e1[:, 1]),
                          tuple(float(v) for v in e2[:, 1])))
        self._props, self._props_braked = props
        m = params.mass
        self._ripple_gain = params.motor_constant * params.ripple_amplitude / m
        self._ripple_k = 2.0 * math.pi / params.ripple_period
        self._ripple_phase = float(params.ripple_phase)
        self._friction = params.friction_coulomb / m
        self._vs = params.friction_smoothing_velocity
        self._z = [0.0] * (n + 1)
        self._za = [0.0] * (n + 1)
        self._zb = [0.0] * (n + 1)
        self._zc = [0.0] * (n + 1)

    def _force(self, z):
        """Nonlinear acceleration n(z) [m/s^2]: ripple and Coulomb friction."""
        acc = 0.0
        if self._ripple_gain:
            acc += self._ripple_gain * math.sin(self._ripple_k * z[0] + self._ripple_phase) \
                * z[self._i_index]
        if self._friction:
            acc -= self._friction * math.tanh(z[1] / self._vs)
        return acc

    def _integrate(self, w, braked):
        """Advance ``self.state`` over one sample by M Lawson RK4 sub-steps."""
        e1, e2, c1, c2 = self._props_braked if braked else self._props
        z, za, zb, zc = self._z, self._za, self._zb, self._zc
        n = self._n
        z[:n] = self.state
        z[n] = za[n] = zb[n] = zc[n] = w
        h = self._h
        h2, h6 = 0.5 * h, h / 6.0
        stage = self._stage_rows
        force = self._force
        rows = range(n + 1)
        for _ in range(self.substeps):
            k1 = force(z)
            for r in stage:  # zb = E2 z, za = zb + h/2 k1 E2 e_v
                v = 0.0
                for j, a in e2[r]:
                    v += a * z[j]
                zb[r] = v
                za[r] = v + h2 * k1 * c2[r]
            k2 = force(za)
            zb[1] += h2 * k2
            k3 = force(zb)
            for r in rows:  # zc = E z (all rows, kept in za), zc = E z + h k3 E2 e_v
                v = 0.0
                for j, a in e1[r]:
                    v += a * z[j]
                za[r] = v
                zc[r] = v + h * k3 * c2[r]
            k4 = force(zc)
            s23 = 2.0 * (k2 + k3)
            for r in rows:
                z[r] = za[r] + h6 * (k1 * c1[r] + s23 * c2[r])
            z[1] += h6 * k4
        self.state = z[:n]

    def _next_noise(self):
        if self._noise_index == len(self._noise):
            self._rng.standard_normal(out=self._noise)
            self._noise_index = 0
        v = self._noise[self._noise_index]
        self._noise_index += 1
        return float(v)

    def _measure(self):
        y = 0.0
        for ci, xi in zip(self._cd, self.state):
            y += ci * xi
        if self._noise_std > 0.0:
            y += self._noise_std * self._next_noise()
        if self._q > 0.0:
            y = self._q * math.floor(y / self._q + 0.5)
        return y

    @property
    def position(self):
        """Noise-free encoder-side position of the current sample [m]."""
        return sum(ci * xi for ci, xi in zip(self._cd, self.state))

    @property
    def time(self):
        """Time of the current sample t_k [s]."""
        return self.sample * self.params.sample_time

    def force_current(self, u):
        """Force-producing current x = g(u) [A] for a command u [A]."""
        if self._tanh:
            if math.isinf(self._i_max):
                return u
            return self._i_max * math.tanh(u / self._i_max)
        return self._saturation.scalar(u)

    def _delayed(self, u):
        """Push u into the delay line and return the command applied now."""
        line = self._delay
        if not line:
            return u
        i = self._delay_index
        out = line[i]
        line[i] = u
        self._delay_index = (i + 1) % len(line)
        return out

    def advance(self, u, braked=False):
        """
        Apply the command u_k over one sample and read the encoder at k + 1.

        Parameters
        ----------
        u : float
            Commanded current [A]. A non-finite command is treated as zero and
            counted in ``nonfinite_commands``.
        braked : bool
            The amplifier is disabled: no current, and the dynamic brake adds
            ``brake_damping`` (``u`` is ignored). The current of the current loop
            drops to zero at once and the delay line is fed zeros.

        Returns
        -------
        float
            The new measurement y_{k+1} [m].

        """
        u = float(u)
        if not math.isfinite(u):
            self.nonfinite_commands += 1
            u = 0.0
        u = self._delayed(0.0 if braked else u)
        w = 0.0 if braked else self.force_current(u)
        if braked and self._lag:
            self.state[-1] = 0.0
        if self._nonlinear:
            self._integrate(w, braked)
        else:
            x = self.state
            self.state = [sum(a * xj for a, xj in zip(row, x)) + b * w
                          for row, b in zip(self._ad_braked if braked else self._ad,
                                            self._bd)]
        self.sample += 1
        self.measurement = self._measure()
        return self.measurement
