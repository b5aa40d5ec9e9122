"""
Learning from what was applied: the trial error corrected for late commands.

In the delay-d loop the plant applies the command of sample k over
``[t_k+d, t_k+d+1]``. A command that came late (realtime) or never is replaced by
the newest one the plant had, so the applied input differs from the intended one
by a known ``delta = u_applied - u`` (the record's rows). With ``u = C e + f +
delta`` the error is ``e = S r - SP (f + delta) - S v`` (paper eq. 2), so

``e_corrected = e + SP_hat delta``

is the error the trial would have had with every command on time, up to the
model error ``(SP - SP_hat) delta`` (and the saturation, which the linear model
does not have). It costs one O(N) filter pass of
:class:`~wirebonder_ff.core.sensitivity.ProcessSensitivity`. Samples without a
measurement (lost encoder samples, ``meta['lost_at']``) are bridged by linear
interpolation of e.

Identification needs the input too: :func:`on_time_record` gives the record of
the trial with every command on time, ``e0 = e + SP_hat delta`` and ``u0 = u + C
SP_hat delta`` (the feedback's answer to the corrected error, by superposition:
``u0 = C e0 + f``), which is periodic again under a periodic excitation.
"""

import numpy as np
from scipy.signal import lfilter

from .feedback import pid_transfer_function
from .trials import TrialRecord

__all__ = ['bad_fraction', 'corrected_error', 'on_time_record']


def bad_fraction(record):
    """
    Return the fraction of samples without a usable measurement.

    Lost (never arrived) and rejected (non-finite) encoder samples count; late
    commands do not (:func:`corrected_error` accounts for them).
    """
    n = max(record.signals.shape[1], 1)
    return (record.meta.get('rejected', 0) + record.meta.get('lost', 0)) / n


def corrected_error(record, sp):
    """
    Return the trial error corrected for the commands the plant did not apply.

    Parameters
    ----------
    record : wirebonder_ff.core.trials.TrialRecord
        The trial (rows ``e``, ``u``, ``u_applied``; ``meta['lost_at']``).
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        SP_hat of the loop (with its delay z^-d).

    Returns
    -------
    numpy.ndarray
        ``e + SP_hat (u_applied - u)`` [m], lost samples bridged; the record's
        ``e`` itself (not a copy) when every command was applied and nothing was
        lost, so a lockstep trial is learned from bit for bit as before.

    """
    e = record.e
    delta = record.u_applied - record.u
    lost = record.meta.get('lost_at') or []
    if not lost and not np.any(delta):
        return e
    out = e + sp.apply(delta) if np.any(delta) else e.copy()
    if lost:
        n = out.size
        mask = np.ones(n, dtype=bool)
        mask[np.asarray(lost, dtype=int)] = False
        if np.any(mask):
            k = np.arange(n)
            out[~mask] = np.interp(k[~mask], k[mask], out[mask])
    return out


def on_time_record(record, sp, gains):
    """
    Return the record the trial would have had with every command on time.

    Parameters
    ----------
    record : wirebonder_ff.core.trials.TrialRecord
        The trial (rows r, y, e, f, u, u_applied; ``meta['lost_at']``).
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        SP_hat of the loop (with its delay z^-d).
    gains : wirebonder_ff.core.feedback.PidGains
        The feedback the trial ran with.

    Returns
    -------
    TrialRecord
        Rows ``r, r - e0, e0, f, u0, u0`` with ``e0`` from :func:`corrected_error`
        and ``u0 = u + C SP_hat delta`` [m, A]; ``meta`` a copy with ``late`` 0,
        ``lost`` 0 and ``lost_at`` empty (bridged) and ``on_time_corrected``
        the number of commands corrected. The record itself when nothing was
        late or lost.

    """
    delta = record.u_applied - record.u
    if not np.any(delta) and not record.meta.get('lost_at'):
        return record
    e0 = corrected_error(record, sp)
    b, a = pid_transfer_function(gains, sp.sample_time)
    u0 = record.u + lfilter(b, a, sp.apply(delta))
    signals = np.vstack([record.r, record.r - e0, e0, record.f, u0, u0])
    meta = dict(record.meta, late=0, lost=0, lost_at=[],
                on_time_corrected=int(np.count_nonzero(delta)))
    return TrialRecord(signals=signals, meta=meta)
