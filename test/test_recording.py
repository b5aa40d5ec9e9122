"""
Trials as rosbag2: write, read back, refuse bad bags; learned_params.yaml; the learn CLI.

Trials come from the offline core (SimulationBackend on a short task); bad bags are
written with the rosbags writer directly, one defect each.
"""

import json
import math
import subprocess

from fixtures import small_config
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from wirebonder_ff.bag_reader import read_servo_streams, read_trial_records
from wirebonder_ff.core.config import load_config
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.trials import TrialRecord
from wirebonder_ff.learn import learn_from_bag, main as learn_main, select_noilc_trial
from wirebonder_ff.learned_params import (controller_key, read_learned_params,
                                          write_learned_params)
from wirebonder_ff.recording import BagError, recorded, TrialBagWriter
from wirebonder_ff.studies import RUN_IN_TRIALS
import yaml

TASK = {'task.distances': [0.01], 'task.accelerations': [50.0], 'task.dwell': 0.01,
        'task.lead': 0.01, 'task.settle': 0.05}
OTHER_TASK = dict(TASK, **{'task.accelerations': [30.0]})
TS = 'std_msgs/msg/Float64MultiArray'


def _config(task=TASK):
    return small_config(controller=task, learner={'ilc.trials': 5})


def _trials(n=2, task=TASK):
    backend = SimulationBackend(_config(task))
    specs = [FeedforwardSpec('none'), FeedforwardSpec('linear', theta=(0.2, 0.06))]
    return backend, [backend.run(specs[i % 2]) for i in range(n)]


def test_records_read_back_value_for_value(tmp_path):
    backend, records = _trials(3)
    records[1].meta['trial_id'] = 7  # metadata of every kind survives
    with TrialBagWriter(tmp_path / 'bag', backend.sample_time, namespace='/axis_x') as bag:
        for rec in records:
            bag.write(rec)
    got = read_trial_records(tmp_path / 'bag')
    assert len(got) == len(records)
    for a, b in zip(got, records):
        assert a.signals.dtype == np.float64 and a.signals.shape == b.signals.shape
        assert np.array_equal(a.signals, b.signals)  # exact, not approximately
        assert a.meta == b.meta
    meta = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['storage_identifier'] == 'mcap'
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert set(topics) == {'/axis_x/trial/record'}  # no servo streams unless asked
    assert topics['/axis_x/trial/record']['topic_metadata']['type'] == TS
    assert topics['/axis_x/trial/record']['message_count'] == 3


def test_bag_messages_are_what_the_controller_publishes(tmp_path):
    # rclpy decodes the bag's CDR into the controller's own message, field for field.
    # (Bytes are not compared: Fast-CDR leaves alignment padding uninitialised.)
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import Float64MultiArray
    from wirebonder_ff.nodes.messages import record_from_message, record_message
    backend, records = _trials(2)
    with TrialBagWriter(tmp_path / 'bag', backend.sample_time) as bag:
        for rec in records:
            bag.write(rec)
    with Reader(tmp_path / 'bag') as reader:
        raws = [bytes(raw) for _, _, raw in reader.messages()]
    assert len(raws) == len(records)
    for raw, rec in zip(raws, records):
        got, sent = deserialize_message(raw, Float64MultiArray), record_message(rec)
        assert [(d.label, d.size, d.stride) for d in got.layout.dim] == \
            [(d.label, d.size, d.stride) for d in sent.layout.dim]
        assert got.layout.data_offset == sent.layout.data_offset
        assert np.array_equal(np.asarray(got.data), np.asarray(sent.data))
        back = record_from_message(got)
        assert np.array_equal(back.signals, rec.signals) and back.meta == rec.meta


def test_servo_streams_match_the_record(tmp_path):
    backend, records = _trials(2)
    with TrialBagWriter(tmp_path / 'bag', backend.sample_time, namespace='axis_y',
                        servo_streams=True) as bag:
        for rec in records:
            bag.write(rec)
    streams = read_servo_streams(tmp_path / 'bag', namespace='/axis_y')
    stamps, y = streams['encoder']
    stamps_u, u = streams['current_command']
    assert np.array_equal(y, np.concatenate([r.y for r in records]))
    assert np.array_equal(u, np.concatenate([r.u for r in records]))
    assert np.array_equal(stamps, stamps_u)
    period = int(round(1e9 * backend.sample_time))
    n = records[0].r.size
    steps = np.diff(stamps)
    assert np.all(steps[:n - 1] == period) and np.all(steps[n:] == period)
    assert steps[n - 1] >= (1 + 1) * period  # the record sits between the trials
    for log in streams['log_times'].values():
        assert np.all(np.diff(log) > 0)
    assert np.array_equal(streams['log_times']['encoder'], stamps)
    # Every record is logged one sample after its trial's last sample.
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / 'bag') as reader:
        conns = [c for c in reader.connections if c.topic == '/axis_y/trial/record']
        logged = [t for _, t, _ in reader.messages(connections=conns)]
    assert logged == [int(stamps[n - 1]) + period, int(stamps[-1]) + period]


def _bad_bag(path, topic='/trial/record', msgtype=TS, messages=()):
    """Write a bag with one connection and raw Float64MultiArray fields per message."""
    ts = get_typestore(Stores.ROS2_KILTED)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conn = writer.add_connection(topic, msgtype, typestore=ts)
    for i, msg in enumerate(messages):
        writer.write(conn, 1000 + i, ts.serialize_cdr(msg, msgtype))
    writer.close()
    return path


def _array(dims, data):
    ts = get_typestore(Stores.ROS2_KILTED).types
    return ts[TS](layout=ts['std_msgs/msg/MultiArrayLayout'](
        dim=[ts['std_msgs/msg/MultiArrayDimension'](label=lab, size=s, stride=st)
             for lab, s, st in dims], data_offset=0), data=np.asarray(data, dtype=float))


def _record_array(meta, signals):
    n = signals.shape[1]
    return _array([(json.dumps(meta), 5, 5 * n), ('sample', n, n)], signals.ravel())


def test_bad_bags_get_a_named_error(tmp_path):
    ok = np.ones((5, 4))
    meta = {'task_id': 'a', 'trial_id': 1, 'samples': 4, 'feedforward': 'none'}
    string_type = get_typestore(Stores.ROS2_KILTED).types['std_msgs/msg/String']
    nan = ok.copy()
    nan[2, 1] = math.nan
    cases = {
        'no such bag': tmp_path / 'missing',
        'not a readable rosbag2': tmp_path / 'empty',
        'missing topic /trial/record': _bad_bag(tmp_path / 'topic', topic='/encoder'),
        'has type std_msgs/msg/String': _bad_bag(
            tmp_path / 'type', msgtype='std_msgs/msg/String',
            messages=[string_type(data='x')]),
        'non-finite': _bad_bag(tmp_path / 'nan', messages=[_record_array(meta, nan)]),
        '2 dimensions': _bad_bag(tmp_path / 'layout', messages=[
            _array([(json.dumps(meta), 20, 20)], ok.ravel())]),
        'values for 5 x 3 samples': _bad_bag(tmp_path / 'size', messages=[
            _array([(json.dumps(meta), 5, 15), ('sample', 3, 3)], ok.ravel())]),
        'not JSON': _bad_bag(tmp_path / 'json', messages=[
            _array([('{task', 5, 20), ('sample', 4, 4)], ok.ravel())]),
        'has no task_id': _bad_bag(tmp_path / 'task', messages=[
            _record_array({'trial_id': 1}, ok)]),
        'trials of different tasks mixed: task_id a and b': _bad_bag(
            tmp_path / 'mixed', messages=[_record_array(meta, ok),
                                          _record_array(dict(meta, task_id='b'), ok)]),
    }
    (tmp_path / 'empty').mkdir()
    for expected, path in cases.items():
        with pytest.raises(BagError) as err:
            read_trial_records(path)
        assert expected in str(err.value) and str(path) in str(err.value), \
            f'{expected!r} not in {err.value}'
    # Asked for, mixed tasks are fine, and a task can be chosen.
    assert len(read_trial_records(tmp_path / 'mixed', mixed_tasks=True)) == 2
    assert read_trial_records(tmp_path / 'mixed', task_id='b')[0].meta['task_id'] == 'b'


def test_params_file_round_trips_exactly(tmp_path):
    theta, phi = [0.1 / 3.0, 1e-5], 2.0 ** 0.5 * 7.0
    path = write_learned_params(tmp_path / 'sub' / 'learned_params.yaml', 'wiener', theta,
                                phi, controller_key('/axis_x'))
    key, values = read_learned_params(path)
    assert key == '/axis_x/controller'
    assert values == {'feedforward.mode': 'wiener', 'feedforward.theta': theta,
                      'feedforward.phi': phi}
    assert 'e-05' in path.read_text() and '1.0e-05' in path.read_text()  # a double for rcl
    assert list(path.parent.iterdir()) == [path]  # no temporary file left
    assert controller_key('') == 'controller' and controller_key('/') == 'controller'
    linear = write_learned_params(tmp_path / 'lin.yaml', 'linear', [0.2, 0.06], math.inf)
    assert read_learned_params(linear) == ('controller', {'feedforward.mode': 'linear',
                                                          'feedforward.theta': [0.2, 0.06]})
    for bad in (('wiener', [0.2, 0.06], math.inf), ('ilc', [0.2, 0.06], 1.0),
                ('wiener', [0.2, 0.06, 1.0], 1.0), ('wiener', [0.2, 0.06], -1.0)):
        with pytest.raises(ValueError):
            write_learned_params(tmp_path / 'bad.yaml', *bad)
    assert not (tmp_path / 'bad.yaml').exists()


def _noilc_bag(tmp_path, trials=5, task=TASK, name='bag'):
    """Run NOILC in memory through a recording backend; return (learner, config, bag)."""
    config = _config(task)
    learner = FeedforwardLearner.from_parameters(config['ilc_learner'],
                                                 config['controller']['servo_rate_hz'])
    backend = SimulationBackend(config)
    with recorded(backend, str(tmp_path / 'bags'), name) as rec_backend:
        learner.run_ilc(rec_backend, trials)
        bag = rec_backend.writer.path
    return learner, config, bag


def _config_file(tmp_path, task=TASK):
    path = tmp_path / 'config.yaml'
    path.write_text(yaml.safe_dump({'controller': {'ros__parameters': task},
                                    'ilc_learner': {'ros__parameters': {'ilc.trials': 5}}}))
    return path


def test_learn_cli_gives_the_in_memory_fit(tmp_path, capsys):
    learner, config, bag = _noilc_bag(tmp_path)
    fit = learner.fit(config.plant.sample_time, config.gains)
    out = tmp_path / 'out'
    assert learn_main(['--bag', str(bag), '--config', str(_config_file(tmp_path)),
                       '--output', str(out)]) == 0, capsys.readouterr().err
    key, values = read_learned_params(out / 'learned_params.yaml')
    assert key == 'controller'
    assert values['feedforward.mode'] == 'wiener'
    assert values['feedforward.theta'] == [float(v) for v in fit.theta]  # exactly
    assert values['feedforward.phi'] == fit.phi
    summary = json.loads((out / 'learn_summary.json').read_text())
    assert summary['noilc']['trial']['rule'] == 'last'
    assert summary['noilc']['trial']['trial_id'] == 5
    assert summary['noilc']['linear']['theta'] == [float(v) for v in learner.linear.theta]
    assert summary['noilc']['config_task'] is True
    assert summary['trials'] == {'noilc': 5}


def test_learn_executable_runs_on_a_bag(tmp_path):
    from ros_harness import install_executable
    exe = install_executable('learn')
    _, _, bag = _noilc_bag(tmp_path, trials=3)
    out = tmp_path / 'out'
    done = subprocess.run([exe, '--bag', str(bag), '--config', str(_config_file(tmp_path)),
                           '--output', str(out), '--namespace', '/axis_x'],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert read_learned_params(out / 'learned_params.yaml')[0] == '/axis_x/controller'
    bad = subprocess.run([exe, '--bag', str(tmp_path / 'nope'), '--config',
                          str(_config_file(tmp_path))], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert bad.returncode == 2 and 'no such bag' in bad.stderr


def test_learn_refuses_mixed_tasks_and_a_wrong_servo_rate(tmp_path, capsys):
    _, config, bag = _noilc_bag(tmp_path, trials=2)
    _, _, other = _noilc_bag(tmp_path, trials=2, task=OTHER_TASK, name='other')
    mixed = tmp_path / 'mixed'
    with TrialBagWriter(mixed, config.plant.sample_time) as writer:
        for path in (bag, other):
            for rec in read_trial_records(path):
                writer.write(rec)
    config_file = _config_file(tmp_path)
    assert learn_main(['--bag', str(mixed), '--config', str(config_file)]) == 2
    assert 'trials of different tasks mixed' in capsys.readouterr().err
    task_id = config.task.task_id
    assert learn_main(['--bag', str(mixed), '--config', str(config_file), '--task-id',
                       task_id, '--output', str(tmp_path / 'out')]) == 0
    rate = tmp_path / 'rate.yaml'
    rate.write_text(yaml.safe_dump({
        'plant_simulator': {'ros__parameters': {'servo_rate_hz': 1000.0}},
        'controller': {'ros__parameters': dict(TASK, servo_rate_hz=1000.0)}}))
    assert learn_main(['--bag', str(bag), '--config', str(rate), '--output',
                       str(tmp_path / 'o2')]) == 2
    assert 'is not the configuration' in capsys.readouterr().err


def test_fitted_trial_is_the_learners_choice():
    def rec(ff, rms, aborted=False, lost=0):
        signals = np.zeros((5, 100))
        signals[2] = rms
        return TrialRecord(signals=signals, meta={'feedforward': ff, 'aborted': aborted,
                                                  'lost': lost, 'task_id': 'a'})
    old_run = [rec('none', 1.0), rec('ilc', 0.001)]
    run = [rec('none', 1.0), rec('ilc', 0.1), rec('ilc', 0.01), rec('ilc', 0.0105),
           rec('ilc', 5.0, aborted=True), rec('ilc', 0.001, lost=2)]
    chosen, rule = select_noilc_trial(old_run + run, max_bad_fraction=0.01)
    assert chosen is run[3] and rule == 'last'  # within 10 % of the best; bad ones skipped
    run.append(rec('ilc', 0.02))
    chosen, rule = select_noilc_trial(old_run + run, max_bad_fraction=0.01)
    assert chosen is run[2] and rule == 'best'


def test_learn_from_bag_needs_noilc_trials(tmp_path):
    backend, records = _trials(2)
    with TrialBagWriter(tmp_path / 'bag', backend.sample_time) as bag:
        bag.write(records[1])  # a linear feedforward trial only
    from wirebonder_ff.core.learning import LearningError
    with pytest.raises(LearningError, match='no NOILC trials'):
        learn_from_bag(tmp_path / 'bag', _config(), tmp_path / 'out')


@pytest.mark.slow
def test_reproduce_records_every_trial_and_learn_agrees(tmp_path):
    from wirebonder_ff.reproduce import main as reproduce_main
    from ros_harness import REPO_ROOT
    # learn has no identification step yet (excitation trials are not learned from), so
    # the run fits on the configured nominal model as learn does: reproduce.identify off.
    data = yaml.safe_load((REPO_ROOT / 'config' / 'wirebonder_ff.yaml').read_text())
    data.setdefault('reproduce', {}).setdefault('ros__parameters', {})['identify'] = False
    config = tmp_path / 'config.yaml'
    config.write_text(yaml.safe_dump(data))
    config = str(config)
    out = tmp_path / 'run'
    assert reproduce_main(['--config', config, '--output', str(out), '--offline',
                           '--quiet']) == 0
    results = json.loads((out / 'results.json').read_text())
    records = read_trial_records(out / 'trials_bag', mixed_tasks=True)
    # The default ilc.initial nominal: NOILC starts with the nominal linear feedforward.
    ilc = [i for i, r in enumerate(records) if r.meta['feedforward'] == 'ilc']
    assert ilc == list(range(ilc[0], ilc[-1] + 1))
    assert records[ilc[0] - 1].meta['feedforward'] == 'linear'
    noilc = records[ilc[0] - 1:ilc[-1] + 1]
    excitation = [r for r in records if r.meta.get('excitation')]
    assert [r.rms_error for r in noilc] == results['noilc']['rms_error']
    bf = load_config(config)['ilc_learner']['ilc_bf.trials']
    flex = len(results['task_flexibility']['references'])
    # each extrapolation trial after its run-in trials with the same feedforward
    ext = len(results['extrapolation']['references']) * (1 + RUN_IN_TRIALS)
    # identification, NOILC, the two fitted feedforwards, ILC-BF (linear and Wiener),
    # extrapolation; the model study: extrapolation per model, ILC-BF per compared model,
    # except for the models whose feedforward is the Wiener or linear fit's (measured_in)
    models = results['models']
    again = [n for n in models if not models[n].get('measured_in')]
    assert sorted(n for n in models if n not in again) == ['linear', 'paper']
    study = len(again) * ext + \
        len([n for n in results['model_choice']['ilc_bf_models'] if n in again]) * flex * bf
    assert len(records) == len(excitation) + len(noilc) + 2 + 2 * flex * bf + 2 * ext + study
    fit = results['wiener_fit']
    assert read_learned_params(out / 'learned_params.yaml')[1] == {
        'feedforward.mode': 'wiener', 'feedforward.theta': fit['theta'],
        'feedforward.phi': fit['phi']}
    assert learn_main(['--bag', str(out / 'trials_bag'), '--config', config, '--output',
                       str(tmp_path / 'learned')]) == 0
    assert (tmp_path / 'learned' / 'learned_params.yaml').read_text() == \
        (out / 'learned_params.yaml').read_text()
    # A second run into the same output replaces the bag.
    assert reproduce_main(['--config', config, '--output', str(out), '--offline',
                           '--quiet']) == 0
    assert len(read_trial_records(out / 'trials_bag', mixed_tasks=True)) == len(records)


def test_recording_parameters_default_off():
    defaults = node_defaults('ilc_learner')
    assert defaults['recording.directory'] == ''
    assert defaults['recording.servo_streams'] is False
