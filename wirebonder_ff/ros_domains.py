"""
ROS domain ids reserved per process, so separate runs on one machine never meet.

An id is reserved by an exclusive ``flock`` on a file per id in the temporary
directory, held until :func:`release_domain_id` or the end of the process (the
kernel drops the lock even when the process is killed). Tests, benchmarks and
the node-set driver of ``reproduce`` all reserve through here.
"""

import contextlib
import fcntl
import itertools
import os
from pathlib import Path
import tempfile

__all__ = ['DOMAIN_ID_MIN', 'DOMAIN_ID_MAX', 'allocate_domain_id', 'release_domain_id',
           'reserved_domain']

DOMAIN_ID_MIN = 1
"""Smallest domain id handed out (0 is the ROS default that other tools use)."""

DOMAIN_ID_MAX = 101
"""Largest domain id handed out: 0..101 is the range that is safe on every platform."""

_LOCK_DIR = Path(tempfile.gettempdir()) / 'wirebonder_ff_ros_domains'
_held_domains = {}
_counter = itertools.count()


def allocate_domain_id():
    """
    Reserve a ROS domain id that no other process using this module holds.

    The search starts at an offset derived from the pid and a per-process
    counter, and skips the caller's own ``ROS_DOMAIN_ID``.

    Returns
    -------
    int
        A domain id in ``DOMAIN_ID_MIN .. DOMAIN_ID_MAX``.

    Raises
    ------
    RuntimeError
        If every id in the range is held.

    """
    _LOCK_DIR.mkdir(parents=True, exist_ok=True)
    n_ids = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    start = (os.getpid() * 31 + next(_counter) * 7) % n_ids
    avoid = os.environ.get('ROS_DOMAIN_ID', '')
    for i in range(n_ids):
        domain_id = DOMAIN_ID_MIN + (start + i) % n_ids
        if domain_id in _held_domains or str(domain_id) == avoid:
            continue
        fd = os.open(str(_LOCK_DIR / f'{domain_id}.lock'), os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held_domains[domain_id] = fd
        return domain_id
    raise RuntimeError(f'all ROS domain ids {DOMAIN_ID_MIN}..{DOMAIN_ID_MAX} are in use')


def release_domain_id(domain_id):
    """
    Give back a domain id reserved by :func:`allocate_domain_id`.

    Parameters
    ----------
    domain_id : int
        The id to release; ids not held by this process are ignored.

    """
    fd = _held_domains.pop(domain_id, None)
    if fd is not None:
        os.close(fd)


@contextlib.contextmanager
def reserved_domain():
    """Reserve a domain id for the ``with`` block; release it afterwards."""
    domain_id = allocate_domain_id()
    try:
        yield domain_id
    finally:
        release_domain_id(domain_id)
