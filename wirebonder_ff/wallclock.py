"""
``reproduce --mode realtime``: the node-set experiment on the wall clock.

:func:`mode_config` writes the configuration with ``mode: realtime`` for
plant_simulator and controller (everything else as given, validated), so the
node set runs the same steps as in lockstep, sampled on the wall clock with the
loop delay ``servo.delay_samples`` of the configuration (realtime needs >= 1).
:func:`servo_counts` gives the per-trial late and lost counts for results.json.
"""

from pathlib import Path

import yaml

from .core.config import load_config

__all__ = ['MODES', 'mode_config', 'servo_counts']

MODES = ('lockstep', 'realtime')
_SERVO_NODES = ('plant_simulator', 'controller')


def mode_config(config_path, output_dir, mode='realtime'):
    """
    Write ``config_path`` with ``mode`` for plant_simulator and controller.

    Parameters
    ----------
    config_path : str or pathlib.Path
        The configuration (``node: ros__parameters:`` form).
    output_dir : pathlib.Path
        Where ``config_<mode>.yaml`` is written.
    mode : str
        ``lockstep`` or ``realtime``.

    Returns
    -------
    tuple
        ``(path, config)``: the file written and its validated Config.

    Raises
    ------
    ValueError
        If the configuration cannot run in that mode (e.g. realtime with
        ``servo.delay_samples`` 0), with the reason.

    """
    data = yaml.safe_load(Path(config_path).read_text()) or {}
    for node in _SERVO_NODES:
        block = data.setdefault(node, {'ros__parameters': {}})
        params = block.setdefault('ros__parameters', {}) or {}
        block['ros__parameters'] = params
        params['mode'] = mode
    path = Path(output_dir) / f'config_{mode}.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, load_config(path)


def servo_counts(records):
    """
    Return the per-trial servo counts of trial records.

    Returns
    -------
    dict
        ``late``, ``lost``, ``rejected`` (lists, one per trial) and ``samples``.

    """
    keys = ('late', 'lost', 'rejected', 'samples')
    return {k: [int(r.meta.get(k, 0)) for r in records] for k in keys}
