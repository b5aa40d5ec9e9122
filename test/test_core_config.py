"""Configuration: the default YAML, the parameter table, and refusals that say why."""

import math
from pathlib import Path

import pytest

from wirebonder_ff.core.config import config_from_dict, load_config
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.parameter_table import check_value, node_defaults, PARAMETERS

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_YAML = ROOT / 'config' / 'wirebonder_ff.yaml'


def params(node, **values):
    return {node: {'ros__parameters': values}}


def test_default_yaml_loads():
    cfg = load_config(DEFAULT_YAML)
    plant = cfg.plant
    assert (plant.mass, plant.motor_constant, plant.damping, plant.i_max) == \
        (0.9, 15.0, 3.0, 10.0)
    assert plant.noise_std == 2e-8 and plant.servo_rate_hz == 2000.0
    nominal = cfg.nominal_model
    assert (nominal.mass, nominal.motor_constant, nominal.damping) == (0.93, 14.6, 2.5)
    assert nominal.i_max == math.inf and nominal.noise_std == 0.0
    assert cfg.task.accelerations == (20.0, 35.0, 50.0, 65.0, 80.0)
    assert cfg.feedforward.mode == 'none'
    ref = design_pid(0.9, 15.0, 60.0)
    assert cfg.gains.kp == pytest.approx(ref.kp, rel=1e-6)
    assert cfg['ilc_learner']['ilc.wf_relative'] == 1e-6
    # Also with a str path, and the defaults equal the file where the file is silent.
    assert load_config(str(DEFAULT_YAML)).values == cfg.values


def test_defaults_of_the_table_are_valid():
    cfg = config_from_dict({})
    for node, specs in PARAMETERS.items():
        for spec in specs:
            assert check_value(node, spec.name, spec.default) == spec.default
            assert spec.description
    assert node_defaults('plant_simulator')['mass'] == cfg['plant_simulator']['mass']


def test_nested_yaml_keys_are_flattened():
    cfg = config_from_dict({'controller': {'ros__parameters': {
        'task': {'distances': [0.02], 'accelerations': [40.0]}}}})
    assert cfg.task.distances == (0.02,) and cfg.task.accelerations == (40.0,)


def message_of(data):
    with pytest.raises(ValueError) as info:
        config_from_dict(data)
    return str(info.value)


def test_unknown_node():
    msg = message_of(params('plant_simulatr', mass=1.0))
    assert "'plant_simulatr'" in msg and 'plant_simulator' in msg   # and the known ones


def test_unknown_parameter():
    msg = message_of(params('plant_simulator', masss=1.0))
    assert "'masss'" in msg and 'plant_simulator' in msg


@pytest.mark.parametrize('node,name,value', [
    ('plant_simulator', 'mass', 'heavy'),
    ('plant_simulator', 'mass', [1.0]),
    ('plant_simulator', 'seed', 1.5),
    ('controller', 'task.distances', 0.01),
    ('controller', 'monitoring.publish', 1),
    ('ilc_learner', 'ilc.trials', True),
])
def test_wrong_type(node, name, value):
    msg = message_of(params(node, **{name: value}))
    assert f'{node}.{name}' in msg
    assert repr(value) in msg or str(value) in msg
    assert 'expected' in msg


@pytest.mark.parametrize('node,name,value,shown_range', [
    ('plant_simulator', 'mass', -1.0, '[0.001, 1000]'),
    ('plant_simulator', 'servo_rate_hz', 5.0, '[10, 100000]'),
    ('plant_simulator', 'noise_std', math.nan, '[0, 0.001]'),
    ('controller', 'u_max', 1e5, '[0.001, 10000]'),
    ('controller', 'task.accelerations', [20.0, -1.0], '[0.001, 10000]'),
    ('ilc_learner', 'ilc.wf_relative', 0.0, '[1e-12, 1e+06]'),
    ('ilc_learner', 'ilc.trials', 0, '[1, 1000]'),
])
def test_out_of_range_names_parameter_value_and_range(node, name, value, shown_range):
    msg = message_of(params(node, **{name: value}))
    assert f'{node}.{name}' in msg
    assert repr(value) in msg
    assert shown_range in msg


def test_wrong_type_names_the_allowed_range():
    msg = message_of(params('plant_simulator', mass='heavy'))
    assert '[0.001, 1000]' in msg


def test_out_of_choices_names_the_choices():
    msg = message_of(params('controller', **{'feedforward.mode': 'magic'}))
    assert "'magic'" in msg and 'none, linear, wiener, ilc' in msg


def test_list_length_is_checked():
    msg = message_of(params('controller', **{'feedforward.theta': [1.0] * 8}))
    assert 'controller.feedforward.theta' in msg and '1 .. 7' in msg  # 7 bases at most
    msg = message_of(params('controller', **{'feedforward.theta': [1.0, 2.0, 3.0]}))
    assert 'feedforward.theta = [1.0, 2.0, 3.0] has 3 values' in msg  # 2 bases


def test_int_for_a_double_is_refused():
    """ROS refuses an int for a double parameter; the offline loader must too."""
    msg = message_of(params('plant_simulator', mass=1))
    assert 'plant_simulator.mass' in msg and '1' in msg


def test_mismatched_servo_rates():
    msg = message_of(params('plant_simulator', servo_rate_hz=1000.0))
    assert 'servo_rate_hz' in msg and '1000.0' in msg and '2000.0' in msg


def test_mismatched_modes():
    msg = message_of(params('plant_simulator', mode='realtime'))
    assert 'mode' in msg and 'realtime' in msg and 'lockstep' in msg


@pytest.mark.parametrize('data,match', [
    (params('controller', **{'task.distances': [0.01, 0.02]}), 'task.distances'),
    (params('plant_simulator', flex_frequency_hz=1500.0), 'flex_frequency_hz'),
    (params('controller', **{'feedback.kd': 1.0, 'feedback.tau': 0.0}), 'tau'),
    (params('reproduce', **{'flexibility.distances': [0.01]}), 'distances'),
    ({'controller': {'ros__parameters': {}, 'extra': {}}}, 'ros__parameters'),
    ([1, 2], 'mapping'),
])
def test_cross_parameter_checks(data, match):
    assert match in message_of(data)


def test_source_is_named(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('plant_simulator:\n  ros__parameters:\n    mass: -2.0\n')
    with pytest.raises(ValueError, match='bad.yaml.*plant_simulator.mass'):
        load_config(path)
    path.write_text('plant_simulator: [unclosed\n')
    with pytest.raises(ValueError, match='not valid YAML'):
        load_config(path)
