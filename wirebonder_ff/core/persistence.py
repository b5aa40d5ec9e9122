"""
Learned state on disk: atomic writes, validated reads.

The learner's state (learned feedforward signals, their reference, fitted
parameters, trial history) is one ``.npz`` file: arrays plus a JSON header with
a format tag and version. Every write goes to a temporary file in the same
directory, is flushed and fsync'ed, then renamed over the old file (atomic on
POSIX) and the directory is fsync'ed, so a crash or ``kill -9`` at any moment
leaves either the old or the new state, never a torn one. A file that cannot be
read, or is not ours, is moved aside with a clear error and the learner starts
clean; nothing is deleted silently.
"""

import io
import json
import os
from pathlib import Path
import tempfile
import time

import numpy as np

__all__ = ['FORMAT', 'VERSION', 'StateError', 'save_state', 'load_state', 'move_aside',
           'clear_state']

FORMAT = 'wirebonder_ff.learner_state'
VERSION = 1


class StateError(ValueError):
    """The state file is corrupt, foreign or of an unknown version."""


def save_state(path, arrays, header):
    """
    Write the state atomically.

    Parameters
    ----------
    path : str or pathlib.Path
        The state file.
    arrays : dict
        ``{name: numpy.ndarray}`` (None values are skipped).
    header : dict
        JSON-serialisable metadata.

    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    doc = {'format': FORMAT, 'version': VERSION, 'saved_unix': time.time(), **header}
    payload = {k: np.asarray(v, dtype=float) for k, v in arrays.items() if v is not None}
    np.savez(buf, __header__=np.frombuffer(json.dumps(doc).encode(), dtype=np.uint8),
             **payload)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            handle.write(buf.getvalue())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_state(path):
    """
    Read and validate the state.

    Parameters
    ----------
    path : str or pathlib.Path
        The state file.

    Returns
    -------
    tuple or None
        ``(arrays, header)``, or None if there is no state file.

    Raises
    ------
    StateError
        If the file is corrupt, not a wirebonder_ff state, of another version,
        or holds non-finite values.

    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.array(data[k]) for k in data.files}
    except Exception as err:  # noqa: B902 - any read failure means a corrupt file
        raise StateError(f'{path}: not a readable state file ({type(err).__name__}: '
                         f'{err})') from None
    raw = arrays.pop('__header__', None)
    if raw is None:
        raise StateError(f'{path}: no header: not a wirebonder_ff state file')
    try:
        header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StateError(f'{path}: corrupt header ({err})') from None
    if not isinstance(header, dict) or header.get('format') != FORMAT:
        raise StateError(f'{path}: not a wirebonder_ff learner state '
                         f'(format {header.get("format") if isinstance(header, dict) else "?"})')
    if header.get('version') != VERSION:
        raise StateError(f'{path}: state version {header.get("version")} is not '
                         f'{VERSION}')
    for name, value in arrays.items():
        if not np.all(np.isfinite(value)):
            raise StateError(f'{path}: array {name} has non-finite values')
    return arrays, header


def move_aside(path):
    """
    Rename a bad state file out of the way.

    Returns
    -------
    pathlib.Path
        Where it went (``<name>.corrupt-<unix time>``).

    """
    path = Path(path)
    stamp = int(time.time())
    target = path.with_name(f'{path.name}.corrupt-{stamp}')
    n = 1
    while target.exists():  # never overwrite an earlier bad file
        target = path.with_name(f'{path.name}.corrupt-{stamp}-{n}')
        n += 1
    os.replace(path, target)
    return target


def clear_state(path):
    """Delete the state file, if any."""
    path = Path(path)
    if path.exists():
        path.unlink()
