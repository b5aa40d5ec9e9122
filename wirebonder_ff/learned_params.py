"""
Learned feedforward parameters as a ROS 2 parameters file (``learned_params.yaml``).

The file holds one block for the controller::

    controller:            # /axis_x/controller when the node set runs in /axis_x
      ros__parameters:
        feedforward.mode: wiener
        feedforward.theta: [0.19, 0.0601]
        feedforward.phi: 10.02

so ``controller --ros-args --params-file config/wirebonder_ff.yaml --params-file
learned_params.yaml`` starts with the learned feedforward (rcl applies both files
in order; the later one wins). rcl matches a node key against the node's fully
qualified name: a plain ``controller`` applies only to ``/controller``, so a
namespaced controller gets its fully qualified name (:func:`controller_key`).
Doubles are written with a decimal point (``1.0``, ``1.0e-05``), as rcl needs
them to be doubles, and with every digit (``repr``), so they read back exactly.
"""

import math
import os
from pathlib import Path
import tempfile

import yaml

from .core.bases import DEFAULT_BASES
from .core.model_specs import controller_parameters
from .core.parameter_table import check_value

__all__ = ['FILE_NAME', 'controller_key', 'learned_params', 'learned_spec_params',
           'write_learned_params', 'write_spec_params', 'read_learned_params',
           'write_fit_params']

FILE_NAME = 'learned_params.yaml'


def controller_key(namespace='', name='controller'):
    """
    Return the params-file key of the controller node.

    Parameters
    ----------
    namespace : str
        The controller's namespace ('' or '/' at the root, e.g. ``/axis_x``).
    name : str
        Its node name, or a name relative to ``namespace`` (``controller``).

    Returns
    -------
    str
        ``controller`` at the root, else ``/axis_x/controller``.

    """
    ns = namespace.strip('/')
    name = name.strip('/')
    return f'/{ns}/{name}' if ns else name


def learned_params(mode, theta, phi=None):
    """
    Return the validated controller parameters of a learned feedforward.

    Parameters
    ----------
    mode : str
        ``wiener`` or ``linear``.
    theta : sequence of float
        ``[theta1 A s/m, theta2 A s^2/m]``: one gain per basis of the paper's class
        (``feedforward.bases`` velocity, acceleration), the class the file holds.
    phi : float, optional
        Saturation parameter [A]; required for ``wiener``, ignored for ``linear``.

    Returns
    -------
    dict
        ``{'feedforward.mode': ..., 'feedforward.theta': [...], 'feedforward.phi': ...}``.

    Raises
    ------
    ValueError
        If a value is outside the controller's parameter table.

    """
    if mode not in ('wiener', 'linear'):
        raise ValueError(f'a learned feedforward is wiener or linear, not {mode!r}')
    values = {'feedforward.mode': mode,
              'feedforward.theta': [float(v) for v in theta]}
    if len(values['feedforward.theta']) != len(DEFAULT_BASES):
        raise ValueError(f'feedforward.theta = {values["feedforward.theta"]} must have one '
                         f'gain per basis of {", ".join(DEFAULT_BASES)}')
    if mode == 'wiener':
        if phi is None or not math.isfinite(float(phi)):
            raise ValueError(f'a wiener feedforward needs a finite phi, got {phi!r}')
        values['feedforward.phi'] = float(phi)
    return {k: check_value('controller', k, v) for k, v in values.items()}


def learned_spec_params(spec):
    """
    Return the validated controller parameters of a learned FeedforwardSpec, any model.

    The paper's class (``[velocity, acceleration]``, ``atanh``) gives the paper's form of
    :func:`learned_params` (plus ``feedforward.preview_samples`` when it is not 0); any
    other model every ``feedforward.*`` parameter it runs with (bases, nonlinearity and its
    parameters, coulomb velocity, ripple period, preview).

    Parameters
    ----------
    spec : wirebonder_ff.core.feedforward.FeedforwardSpec
        Mode ``wiener`` or ``linear``.

    Returns
    -------
    dict

    """
    if spec.mode not in ('wiener', 'linear'):
        raise ValueError(f'a learned feedforward is wiener or linear, not {spec.mode!r}')
    if tuple(spec.bases) == DEFAULT_BASES and spec.nonlinearity == 'atanh':
        values = learned_params(spec.mode, spec.theta, spec.phi if spec.mode == 'wiener'
                                else None)
        if spec.preview_samples:
            values['feedforward.preview_samples'] = check_value(
                'controller', 'feedforward.preview_samples', int(spec.preview_samples))
        return values
    return {k: check_value('controller', k, v) for k, v in controller_parameters(spec).items()}


def write_spec_params(path, spec, node_key='controller'):
    """Write ``learned_params.yaml`` of a FeedforwardSpec (:func:`learned_spec_params`)."""
    return _write(Path(path), learned_spec_params(spec), node_key)


def write_learned_params(path, mode, theta, phi=None, node_key='controller'):
    """
    Write ``learned_params.yaml`` atomically (temporary file, fsync, rename).

    Parameters
    ----------
    path : str or pathlib.Path
        The file; its folder is created.
    mode, theta, phi
        See :func:`learned_params`.
    node_key : str
        The controller's key (:func:`controller_key`).

    Returns
    -------
    pathlib.Path
        ``path``.

    """
    return _write(Path(path), learned_params(mode, theta, phi), node_key)


def _write(path, values, node_key):
    """Write one controller block of ``values`` atomically."""
    text = ('# Learned feedforward of wirebonder_ff: pass after the configuration,\n'
            '#   --params-file config/wirebonder_ff.yaml --params-file ' f'{path.name}\n'
            + yaml.safe_dump({node_key: {'ros__parameters': values}}, sort_keys=False,
                             default_flow_style=None))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a power cut
    finally:
        os.close(dir_fd)
    return path


def read_learned_params(path):
    """
    Read and validate a ``learned_params.yaml``.

    Returns
    -------
    tuple
        ``(node_key, values)`` with the controller parameters.

    Raises
    ------
    ValueError
        If the file is not one controller block of valid feedforward parameters.

    """
    with open(path, encoding='utf-8') as handle:
        data = yaml.safe_load(handle)
    if not isinstance(data, dict) or len(data) != 1:
        raise ValueError(f'{path}: expected one node block')
    (key, block), = data.items()
    if not isinstance(block, dict) or set(block) != {'ros__parameters'} or \
            not isinstance(block['ros__parameters'], dict):
        raise ValueError(f'{path}: {key} must hold exactly one ros__parameters block')
    values = block['ros__parameters']
    unknown = sorted(k for k in values if not k.startswith('feedforward.'))
    if unknown:
        raise ValueError(f'{path}: not feedforward parameters: {", ".join(unknown)}')
    try:
        return key, {k: check_value('controller', k, v) for k, v in values.items()}
    except (KeyError, ValueError) as err:
        raise ValueError(f'{path}: {err}') from None


def write_fit_params(path, fit, node_key='controller'):
    """
    Write the params file of a fit given as ``WienerFit.as_dict()`` (phi None: linear).

    Returns
    -------
    pathlib.Path
        ``path``.

    """
    phi = fit.get('phi')
    return write_learned_params(path, 'linear' if phi is None else 'wiener', fit['theta'],
                                phi, node_key)
