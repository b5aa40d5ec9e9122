"""parameter_message / parameter_value: the one conversion to and from rcl_interfaces."""

import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType, ParameterValue
from rclpy.parameter import Parameter
from wirebonder_ff.nodes.parameters import parameter_message, parameter_value

T = ParameterType


@pytest.mark.parametrize('value, kind, back', [
    (3, T.PARAMETER_INTEGER, 3),
    (True, T.PARAMETER_BOOL, True),
    (2.5, T.PARAMETER_DOUBLE, 2.5),
    ('wiener', T.PARAMETER_STRING, 'wiener'),
    ([1, 2], T.PARAMETER_INTEGER_ARRAY, [1, 2]),
    ([True, False], T.PARAMETER_BOOL_ARRAY, [True, False]),
    (['a', 'b'], T.PARAMETER_STRING_ARRAY, ['a', 'b']),
    ([0.5, 2], T.PARAMETER_DOUBLE_ARRAY, [0.5, 2.0]),
    ((1, 2), T.PARAMETER_DOUBLE_ARRAY, [1.0, 2.0]),
    (np.array([1.5, -2.0]), T.PARAMETER_DOUBLE_ARRAY, [1.5, -2.0]),
    (np.arange(3), T.PARAMETER_DOUBLE_ARRAY, [0.0, 1.0, 2.0]),
    (np.float64(0.25), T.PARAMETER_DOUBLE, 0.25),
    (np.int64(7), T.PARAMETER_INTEGER, 7),
    ([], T.PARAMETER_DOUBLE_ARRAY, []),
])
def test_round_trip(value, kind, back):
    msg = parameter_message('p', value)
    assert msg.name == 'p'
    assert msg.value.type == kind
    got = parameter_value(msg.value)
    assert got == back and type(got) is type(back)
    if isinstance(back, list) and back:
        assert all(type(a) is type(b) for a, b in zip(got, back))
    # rclpy reads the message back to the same value.
    read = Parameter.from_parameter_msg(msg).value
    assert (list(read) if isinstance(back, list) else read) == back


def test_refusals():
    with pytest.raises(TypeError):
        parameter_message('p', None)
    with pytest.raises(TypeError):
        parameter_message('p', {'a': 1})
    with pytest.raises(ValueError, match='not set'):
        parameter_value(ParameterValue())
