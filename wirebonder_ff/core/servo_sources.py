"""
More than one source on a servo topic: detection from publisher counts and stamps.

A servo topic (``encoder`` into the controller, ``current_command`` into the
plant) must have exactly one publisher: a second plant, a replayed bag or a test
tool on it mixes two streams of samples. :class:`SourceGuard` tells, from two
independent signs, whether that is the case now:

- the publisher count of each topic (checked on a slow timer, never per sample),
  more than the allowed number is a fault while it lasts;
- the stamps of the accepted samples: a stamp discontinuity (time going back, or
  jumping forward by more than ``jump_limit``) is what a restarted plant does
  once; :data:`INTERLEAVED_JUMPS` of them within :data:`WINDOW` seconds are two
  interleaved sequences, a fault until no discontinuity came for ``WINDOW``.

ROS-free: the node feeds it counts, stamps and its monotonic clock.
"""

from collections import deque

__all__ = ['WINDOW', 'INTERLEAVED_JUMPS', 'BACK_SLACK', 'FORWARD_LIMIT', 'discontinuous',
           'SourceGuard']

WINDOW = 1.0
"""Seconds over which stamp discontinuities count, and without one to clear [s]."""

INTERLEAVED_JUMPS = 2
"""Stamp discontinuities within :data:`WINDOW` that mean interleaved sequences."""


BACK_SLACK = 0.1
"""Stamps going back by at most this are reordered samples (out of order), not a jump [s]."""

FORWARD_LIMIT = 1.0
"""Stamps jumping forward by more than this are not lost samples but a jump [s]."""


def discontinuous(previous_ns, t_ns):
    """
    Tell whether stamp ``t_ns`` does not continue the sequence that ended at ``previous_ns``.

    Parameters
    ----------
    previous_ns, t_ns : int
        Stamps [ns]; ``previous_ns < 0``: no sequence yet (never discontinuous).

    """
    if previous_ns < 0:
        return False
    step = t_ns - previous_ns
    return step < -BACK_SLACK * 1e9 or step > FORWARD_LIMIT * 1e9


class SourceGuard:
    """
    Fault state of the servo topics of one node.

    Parameters
    ----------
    allowed : dict
        ``{topic: publishers allowed}`` (``{'encoder': 1, 'current_command': 1}``
        for the controller, which publishes ``current_command`` itself).
    stamp_topic : str
        The topic whose stamps :meth:`stamp` sees (its name in the reason).

    """

    def __init__(self, allowed, stamp_topic):
        self.allowed = dict(allowed)
        self.stamp_topic = stamp_topic
        self.counts = dict.fromkeys(self.allowed, 0)
        self._jumps = deque(maxlen=INTERLEAVED_JUMPS)
        self.discontinuities = 0

    def publishers(self, topic, count):
        """Take the publisher count of ``topic`` (from the slow timer)."""
        self.counts[topic] = int(count)

    def discontinuity(self, now):
        """Note a stamp discontinuity of the stamp topic at monotonic time ``now`` [s]."""
        self.discontinuities += 1
        self._jumps.append(now)

    def settled(self, now):
        """Tell whether no stamp discontinuity came within :data:`WINDOW` of ``now``."""
        return not self._jumps or now - self._jumps[-1] > WINDOW

    def interleaved(self, now):
        """Tell whether the stamps look like interleaved sequences at ``now`` [s]."""
        jumps = self._jumps
        return (len(jumps) == INTERLEAVED_JUMPS and jumps[-1] - jumps[0] <= WINDOW
                and now - jumps[-1] <= WINDOW)

    def reason(self, now):
        """
        Return why the servo topics are not safe to run a trial on, or ''.

        Parameters
        ----------
        now : float
            Monotonic time [s].

        Returns
        -------
        str
            E.g. ``'2 publishers on encoder (1 allowed)'``; '' when all is well.

        """
        parts = [f'{n} publishers on {topic} ({self.allowed[topic]} allowed)'
                 for topic, n in self.counts.items() if n > self.allowed[topic]]
        if self.interleaved(now):
            parts.append(f'interleaved stamps on {self.stamp_topic} ({INTERLEAVED_JUMPS} '
                         f'discontinuities within {WINDOW:g} s): more than one source')
        return '; '.join(parts)
