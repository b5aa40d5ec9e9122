"""
Period and latency statistics of a servo loop (for the nodes' diagnostics).

Preallocated ring buffers: recording a sample allocates nothing.
"""

import time

import numpy as np

__all__ = ['LoopStatistics']


class LoopStatistics:
    """
    Period and latency statistics of a servo loop in preallocated ring buffers.

    Parameters
    ----------
    capacity : int
        Number of recent samples kept for the percentiles.

    """

    def __init__(self, capacity=8192):
        self._period = np.zeros(capacity)
        self._latency = np.zeros(capacity)
        self._n_period = 0
        self._n_latency = 0
        self._last = None
        self.samples = 0
        self.window_start = time.monotonic()
        self.window_samples = 0
        np.percentile(self._period[:2], [50, 99])  # numpy's lazy set-up (15 ms) happens here

    def tick(self, now):
        """Record one loop iteration at monotonic time ``now`` [s]."""
        if self._last is not None:
            self._period[self._n_period % self._period.size] = now - self._last
            self._n_period += 1
        self._last = now
        self.samples += 1
        self.window_samples += 1

    def latency(self, seconds):
        """Record one latency [s], e.g. from a deadline to the command's arrival."""
        self._latency[self._n_latency % self._latency.size] = seconds
        self._n_latency += 1

    def summary(self, nominal_period):
        """
        Return rate and jitter figures for diagnostics, and reset the rate window.

        Parameters
        ----------
        nominal_period : float
            The loop's nominal period [s].

        Returns
        -------
        dict
            ``rate_hz``, ``jitter_us_p50``, ``jitter_us_p99``, ``jitter_us_max``,
            ``latency_us_p99`` (where available).

        """
        now = time.monotonic()
        span = now - self.window_start
        out = {'rate_hz': self.window_samples / span if span > 0 else 0.0,
               'samples': self.samples}
        self.window_start, self.window_samples = now, 0
        n = min(self._n_period, self._period.size)
        if n:
            jitter = np.abs(self._period[:n] - nominal_period) * 1e6
            out.update(jitter_us_p50=float(np.percentile(jitter, 50)),
                       jitter_us_p99=float(np.percentile(jitter, 99)),
                       jitter_us_max=float(np.max(jitter)))
        n = min(self._n_latency, self._latency.size)
        if n:
            out['latency_us_p99'] = float(np.percentile(self._latency[:n], 99) * 1e6)
        return out
