"""
ROS-free numerical core of wirebonder_ff.

Array convention (the one used by every module of the core): a signal of one
trial is a 1-D ``numpy.ndarray`` of ``float64`` over time, length ``N``, sample
``k`` at time ``t_k = k * Ts``. Several signals of one trial are stacked as rows,
shape ``(n_signals, N)`` (signals x time). State vectors are 1-D of length ``n``.
SI units throughout: metres, seconds, amperes, newtons, kilograms.
"""
