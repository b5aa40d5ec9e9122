"""reproduce --mode: the configuration with the servo modes set, and the refusals."""

from pathlib import Path

import pytest
from wirebonder_ff.reproduce import main
from wirebonder_ff.wallclock import mode_config, servo_counts
import yaml

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'wirebonder_ff.yaml'


def test_mode_config_sets_both_servo_nodes(tmp_path):
    path, config = mode_config(CONFIG, tmp_path, 'realtime')
    assert config['plant_simulator']['mode'] == config['controller']['mode'] == 'realtime'
    assert config['controller']['servo.delay_samples'] >= 1
    original = yaml.safe_load(CONFIG.read_text())
    written = yaml.safe_load(path.read_text())
    assert written['ilc_learner'] == original['ilc_learner']


def test_mode_realtime_refuses_no_loop_delay(tmp_path):
    data = yaml.safe_load(CONFIG.read_text())
    for node in ('plant_simulator', 'controller'):
        data[node]['ros__parameters']['servo.delay_samples'] = 0
    source = tmp_path / 'd0.yaml'
    source.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match='cannot run in realtime'):
        mode_config(source, tmp_path, 'realtime')
    assert main(['--config', str(source), '--output', str(tmp_path / 'out'),
                 '--mode', 'realtime']) == 2
    assert main(['--config', str(CONFIG), '--output', str(tmp_path / 'out'), '--offline',
                 '--mode', 'realtime']) == 2


def test_servo_counts():
    class Rec:

        def __init__(self, **meta):
            self.meta = meta

    counts = servo_counts([Rec(late=3, lost=1, samples=10), Rec(samples=10)])
    assert counts == {'late': [3, 0], 'lost': [1, 0], 'rejected': [0, 0], 'samples': [10, 10]}
