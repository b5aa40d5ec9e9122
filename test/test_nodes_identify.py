"""
Identification through the node set: excitation trials and ``/ilc_learner/identify``.

- An excitation trial through the controller
  (:meth:`wirebonder_ff.nodes.controller_client.ControllerBackend.run_excitation`:
  ``task.kind`` reference) equals
  :meth:`wirebonder_ff.core.simulated_backend.SimulationBackend.run_excitation` bit for
  bit on the same configuration (lockstep, same seed), homing included, and the
  controller is back on its task afterwards; a signal set for one task is refused on
  another of the same length.
- ``/ilc_learner/identify`` on a plant with a flexible mode identifies it (3 %) and
  m/Kf (2 %) and shows the model as the learner's parameters; it is refused while busy
  and when the plant is too noisy for a fit, and the learner keeps its model then.
"""

import contextlib
import math
import threading

from node_client import config_dict, node_command, node_set, write_config
import numpy as np
import pytest
from ros_harness import launched, ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.excitation import design_excitation
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.simulated_backend import SimulationBackend
import yaml

pytestmark = [pytest.mark.ros, pytest.mark.slow]

FLEX = {'flex_frequency_hz': 400.0, 'flex_damping': 0.02, 'seed': 5}
MODEL = ['model.mass', 'model.damping', 'model.motor_constant']


@contextlib.contextmanager
def _backend(ros):
    """Yield a ControllerBackend on its own node and executor thread (its calls block)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from wirebonder_ff.nodes.controller_client import ControllerBackend
    node = rclpy.create_node('test_backend', context=ros.context)
    executor = MultiThreadedExecutor(num_threads=2, context=ros.context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        backend = ControllerBackend(node, 'controller', lambda: 60.0)
        backend.refresh()
        yield backend
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()


@contextlib.contextmanager
def _with_learner(ros, params):
    """Plant and controller from the install tree, then the learner."""
    cmd = node_command('ilc_learner', params)
    with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
        with launched([cmd], ros.env, names=['ilc_learner']) as (learner,):
            client.procs.append(learner)
            client.wait_for_nodes(['ilc_learner'])
            yield client


@pytest.mark.timeout(180)
def test_excitation_trial_equals_the_core_and_the_task_comes_back(tmp_path):
    data = config_dict(plant={'seed': 11})
    params = write_config(tmp_path / 'params.yaml', data)
    sim = SimulationBackend(config_from_dict(data))
    # Start 2 mm away from where the stage is: homed to first, in both.
    ex = design_excitation(sim.sample_time, 10.0, 12.0, start=0.002)
    spec = FeedforwardSpec('none')
    expected = [sim.run(spec), sim.run_excitation(ex.r, ex.f), sim.run(spec)]
    names = ['task.kind', 'task.reference', 'feedforward.mode', 'feedforward.signal']
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, _):
            before = client.get_parameters('controller', names)
            with _backend(ros) as backend:
                got = [backend.run(spec), backend.run_excitation(ex.r, ex.f),
                       backend.run(spec)]
            after = client.get_parameters('controller', names)
            # A learned signal runs only on its own task: same length, other task.
            n = got[0].signals.shape[1]
            client.set_ok('controller', {'feedforward.signal': [0.0] * n,
                                         'feedforward.mode': 'ilc'})
            client.set_ok('controller', {'task.distances': [0.012],
                                         'task.accelerations': [60.0]})
            ok, reply = client.trigger('controller/start_trial')
            assert not ok and 'set for task' in reply['error'], reply
            client.set_ok('controller', {'task.distances': [0.01],
                                         'task.accelerations': [50.0]})
            ok, reply = client.trigger('controller/start_trial')  # its own task again
            assert ok, reply
    assert after == before and after['task.kind'] == 'moves'
    for j, (rec, ref) in enumerate(zip(got, expected)):
        assert rec.signals.shape == ref.signals.shape, j
        assert np.array_equal(rec.signals, ref.signals), \
            f'trial {j}: max |diff| {np.max(np.abs(rec.signals - ref.signals)):.3g}'
        for key in ('samples', 'clipped', 'saturated', 'aborted', 'homing_samples'):
            assert rec.meta.get(key) == ref.meta.get(key), (j, key)
    exc = got[1]
    assert exc.meta['excitation'] is True and not exc.meta['aborted']
    assert exc.meta['task_id'].startswith('ref-')
    assert exc.meta['task_id'] != got[0].meta['task_id'] == got[2].meta['task_id']
    assert 'excitation' not in got[2].meta
    assert exc.meta['homing_samples'] > 0 and got[2].meta['homing_samples'] > 0
    assert np.array_equal(exc.r, ex.r) and np.array_equal(exc.f, ex.f)
    assert got[2].meta['homed_from'] == pytest.approx(ex.r[-1], abs=1e-4)


def _progress(client):
    from std_msgs.msg import String
    return client.collect(String, 'ilc_learner/progress',
                          convert=lambda m: yaml.safe_load(m.data))


@pytest.mark.timeout(240)
def test_identify_service_finds_the_flexible_mode_and_sets_the_model(tmp_path):
    # With a 2 % force ripple over 20 mm: the reply carries the ripple read off the
    # excitation records (the core's estimate; test_core_force_ripple.py).
    data = config_dict(plant={**FLEX, 'force_ripple.amplitude': 0.02,
                              'force_ripple.period': 0.02, 'force_ripple.phase': 0.5})
    params = write_config(tmp_path / 'params.yaml', data)
    truth = config_from_dict(data).plant
    with ros_context() as ros:
        with _with_learner(ros, params) as client:
            progress = _progress(client)
            ok, reply = client.trigger('ilc_learner/identify', timeout=180.0)
            assert ok, f'{reply}\n{client.logs()}'
            model = client.get_parameters('ilc_learner', MODEL)
            flex = [n for n in ('model.flex_frequency_hz', 'model.flex_damping')
                    if n not in reply['not_declared']]
            flex_values = client.get_parameters('ilc_learner', flex) if flex else {}
            task = client.get_parameters('controller', ['task.kind', 'feedforward.mode'])
            client.spin_for(0.3)
    ident = reply['identification']
    assert set(ident) >= {'mass_over_kf', 'damping_over_kf', 'flex_modes', 'fit_error',
                          'seconds', 'force_ripple'}
    ripple = ident['force_ripple']
    assert ripple['found'], ripple
    assert ripple['period'] == pytest.approx(0.02, rel=5e-3)
    assert ripple['amplitude'] == pytest.approx(0.02, rel=0.05)
    assert math.remainder(ripple['phase'] - 0.5, 2 * math.pi) == pytest.approx(0.0, abs=0.1)
    assert ident['mass_over_kf'] == pytest.approx(truth.mass / truth.motor_constant, rel=0.02)
    (mode,) = ident['flex_modes']
    assert mode['frequency_hz'] == pytest.approx(400.0, rel=0.03)
    assert reply['trials'] >= 1 and reply['seconds'] > 0.0
    # The learner's own parameters show the identified model (Kf stays configured).
    kf = model['model.motor_constant']
    assert model['model.mass'] == pytest.approx(kf * ident['mass_over_kf'], rel=1e-9)
    assert model['model.damping'] == pytest.approx(kf * ident['damping_over_kf'], rel=1e-9)
    assert reply['parameters']['model.mass'] == model['model.mass']
    assert flex == ['model.flex_frequency_hz', 'model.flex_damping']
    for name, key in (('model.flex_frequency_hz', 'frequency_hz'),
                      ('model.flex_damping', 'damping')):
        assert flex_values[name] == pytest.approx([mode[key]], rel=1e-9)
    assert task == {'task.kind': 'moves', 'feedforward.mode': 'none'}
    assert any(p.get('call') == 'identify' and 'trial' in p for p in progress), progress
    assert list(tmp_path.rglob('learner_state.npz')), 'no state saved'


@pytest.mark.timeout(240)
def test_identify_refused_when_busy_and_on_a_noisy_plant(tmp_path):
    data = config_dict(plant={'noise_std': 1e-5, 'seed': 3})
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with _with_learner(ros, params) as client:
            before = client.get_parameters('ilc_learner', MODEL)
            first = client.trigger_async('ilc_learner/identify')
            client.spin_for(0.2)
            ok_busy, busy = client.trigger('ilc_learner/identify')
            ok_ilc, ilc = client.trigger('ilc_learner/run_ilc')
            response = client.result(first, timeout=180.0, what='identify')
            after = client.get_parameters('ilc_learner', MODEL)
            kind = client.get_parameters('controller', ['task.kind'])
    reply = yaml.safe_load(response.message)
    assert not ok_busy and 'busy' in busy['error'], busy
    assert not ok_ilc and 'busy' in ilc['error'], ilc
    assert not response.success, reply
    assert reply['error'], reply  # the reason (the core's: the SNR is too low)
    assert after == before
    assert kind == {'task.kind': 'moves'}
