"""
The learner's state file: atomic writes, validated reads, bad files moved aside.

Unit level (:mod:`wirebonder_ff.core.persistence`): a crash between the temporary write
and the rename leaves the old state (``os.replace`` made to fail); the learner's state
round-trips exactly through the file; a file that is not a readable state of our format
and version is refused with a reason. Node level: three learners (renamed, each with
its own ``state_dir``) start on a garbage file, on a valid ``.npz`` that is not ours,
and on one with another format tag; each starts, logs that the file was refused and
moved aside (still on disk, byte for byte, as ``learner_state.npz.corrupt-<time>``),
and run_ilc then works from scratch.
"""

import json
import os
import time

from node_client import config_dict, node_command, NodeClient
import numpy as np
import pytest
from ros_harness import launched, ros_context
from std_srvs.srv import Trigger
from wirebonder_ff.core import persistence
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.persistence import load_state, move_aside, save_state, StateError
from wirebonder_ff.core.simulated_backend import SimulationBackend
import yaml

STATE = 'learner_state.npz'


def _npz_with_header(path, header, **arrays):
    np.savez(path, __header__=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
             **arrays)


def write_garbage(path):
    """Write a file that is not an .npz at all."""
    path.write_bytes(b'\x93NUMPY? no: ' + bytes(range(256)) * 4)


def write_foreign(path):
    """Write a valid .npz of somebody else's (no header)."""
    np.savez(path, weights=np.arange(5.0), bias=np.ones(2))


def write_wrong_tag(path):
    """Write an .npz with the header of another format."""
    _npz_with_header(path, {'format': 'other_tool.learner_state', 'version': 1},
                     feedforward=np.zeros(4))


BAD_FILES = {'garbage': (write_garbage, 'not a readable state file'),
             'foreign': (write_foreign, 'not a wirebonder_ff state file'),
             'wrong_tag': (write_wrong_tag, 'format other_tool.learner_state')}


# -- unit level ---------------------------------------------------------------------

def _arrays(n=5, scale=1.0):
    r = np.linspace(0.0, 0.01, n)
    return {'reference': r, 'feedforward': scale * np.sin(r), 'next_feedforward': None}


def test_a_failed_rename_leaves_the_old_state_and_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / STATE
    save_state(path, _arrays(), {'task_id': 'old', 'noilc_rms': [1.0]})
    before = path.read_bytes()

    def crash(src, dst):
        raise OSError('simulated crash between the temporary write and the rename')

    monkeypatch.setattr(os, 'replace', crash)
    with pytest.raises(OSError, match='simulated crash'):
        save_state(path, _arrays(scale=2.0), {'task_id': 'new', 'noilc_rms': [1.0, 0.5]})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [STATE]
    arrays, header = load_state(path)
    assert header['task_id'] == 'old'
    np.testing.assert_array_equal(arrays['feedforward'], _arrays()['feedforward'])


def test_a_temporary_file_left_by_a_kill_does_not_disturb_the_state(tmp_path):
    path = tmp_path / STATE
    save_state(path, _arrays(), {'task_id': 'kept'})
    # kill -9 after the temporary write: its file stays (the cleanup never runs).
    (tmp_path / f'{STATE}.abc123.tmp').write_bytes(b'half a state')
    assert load_state(path)[1]['task_id'] == 'kept'
    save_state(path, _arrays(scale=3.0), {'task_id': 'next'})
    assert load_state(path)[1]['task_id'] == 'next'


def test_the_learned_state_round_trips_through_the_file(tmp_path):
    config = config_from_dict(config_dict())
    backend = SimulationBackend(config)
    learner = FeedforwardLearner(config.nominal_model)
    learner.run_ilc(backend, 3)
    learner.fit(backend.sample_time, backend.gains)
    learner.run_ilc_bf(backend, 2, 'wiener')
    learner.run_ilc_bf(backend, 2, 'linear')
    path = tmp_path / STATE
    save_state(path, *learner.state())

    restored = FeedforwardLearner(config.nominal_model)
    restored.restore(*load_state(path))
    (a0, h0), (a1, h1) = learner.state(), restored.state()
    assert sorted(a0) == sorted(a1)
    for name in a0:
        np.testing.assert_array_equal(a1[name], a0[name], err_msg=name)
    assert json.loads(json.dumps(h1)) == json.loads(json.dumps(h0))
    assert restored.noilc_rms == learner.noilc_rms and len(restored.noilc_rms) == 3
    assert restored.wiener.as_dict() == learner.wiener.as_dict()
    assert restored.linear.as_dict() == learner.linear.as_dict()
    assert set(restored.ilc_bf) == {'wiener', 'linear'}
    for mode, result in learner.ilc_bf.items():
        np.testing.assert_array_equal(restored.ilc_bf[mode].theta, result.theta)
        assert restored.ilc_bf[mode].phi == result.phi
    # The restored signal gives the same fit.
    again = restored.fit(backend.sample_time, backend.gains)
    np.testing.assert_allclose(again.theta, learner.wiener.theta, rtol=1e-12)
    assert again.phi == pytest.approx(learner.wiener.phi, rel=1e-12)


@pytest.mark.parametrize('name', sorted(BAD_FILES))
def test_a_bad_file_is_refused_with_the_reason(tmp_path, name):
    write, reason = BAD_FILES[name]
    path = tmp_path / STATE
    write(path)
    with pytest.raises(StateError, match=reason):
        load_state(path)


@pytest.mark.parametrize('header, arrays, reason', [
    ({'format': persistence.FORMAT, 'version': 99}, {}, 'state version 99'),
    ({'format': persistence.FORMAT, 'version': persistence.VERSION},
     {'feedforward': np.array([0.0, np.nan])}, 'non-finite'),
    (None, {}, 'corrupt header'),
])
def test_another_version_non_finite_values_or_a_torn_header_are_refused(
        tmp_path, header, arrays, reason):
    path = tmp_path / STATE
    if header is None:
        np.savez(path, __header__=np.frombuffer(b'{"format": "wirebo', dtype=np.uint8))
    else:
        _npz_with_header(path, header, **arrays)
    with pytest.raises(StateError, match=reason):
        load_state(path)


def test_move_aside_keeps_the_file_under_a_corrupt_name(tmp_path):
    path = tmp_path / STATE
    write_garbage(path)
    content = path.read_bytes()
    target = move_aside(path)
    assert not path.exists()
    assert target.parent == tmp_path and target.name.startswith(f'{STATE}.corrupt-')
    assert target.read_bytes() == content


def test_two_bad_files_moved_aside_in_one_second_are_both_kept(tmp_path):
    path = tmp_path / STATE
    path.write_bytes(b'first bad file')
    second = int(time.time())
    while int(time.time()) != second + 1:  # start at the beginning of a second
        time.sleep(0.01)
    move_aside(path)
    path.write_bytes(b'second bad file')
    move_aside(path)
    kept = sorted(p.read_bytes() for p in tmp_path.glob(f'{STATE}.corrupt-*'))
    assert kept == [b'first bad file', b'second bad file']


# -- node level ---------------------------------------------------------------------

@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_learner_starts_on_a_bad_state_file_moves_it_aside_and_learns(tmp_path):
    names = {kind: f'learner_{kind}' for kind in BAD_FILES}
    data = config_dict()
    del data['ilc_learner']
    originals = {}
    for kind, name in names.items():
        folder = tmp_path / name
        folder.mkdir()
        BAD_FILES[kind][0](folder / STATE)
        originals[kind] = (folder / STATE).read_bytes()
        data[name] = {'ros__parameters': {'ilc.trials': 2, 'state_dir': str(folder)}}
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump(data, sort_keys=False), encoding='utf-8')
    cmds = [node_command('plant_simulator', params), node_command('controller', params)]
    cmds += [node_command('ilc_learner', params,
                          ['-r', f'__node:={name}', '-p', f'state_dir:={tmp_path / name}'])
             for name in names.values()]
    replies = {}
    with ros_context() as ros:
        with launched(cmds, ros.env, names=['plant_simulator', 'controller'] +
                      list(names.values())) as procs:
            client = NodeClient(ros, procs=procs)
            client.wait_for_nodes(['plant_simulator', 'controller'])
            for name in names.values():
                client.wait_for_service(Trigger, f'{name}/run_ilc')
            assert all(p.running() for p in procs), client.logs()
            records = client.collect_records()
            logs = {kind: procs[2 + i].stderr + procs[2 + i].stdout
                    for i, kind in enumerate(names)}
            for kind, name in names.items():
                replies[kind] = client.trigger(f'{name}/run_ilc', timeout=60.0)
            assert client.spin_until(lambda: len(records) >= 2 * len(names), 10.0)
    for kind, name in names.items():
        folder = tmp_path / name
        reason = BAD_FILES[kind][1]
        assert 'state file refused and moved to' in logs[kind], logs[kind]
        assert reason in logs[kind], (reason, logs[kind])
        moved = list(folder.glob(f'{STATE}.corrupt-*'))
        assert len(moved) == 1 and str(moved[0]) in logs[kind], (moved, logs[kind])
        assert moved[0].read_bytes() == originals[kind]  # still on disk, unchanged
        ok, reply = replies[kind]
        assert ok, (kind, reply)
        assert len(reply['rms_error']) == 2
        # Learned from scratch, and persisted as a valid state again.
        arrays, header = load_state(folder / STATE)
        assert len(header['noilc_rms']) == 2 and 'next_feedforward' in arrays
    # Each run_ilc started from scratch: its first trial ran the nominal model's
    # rigid-body feedforward (ilc.initial: nominal, the controller's linear mode).
    assert [r.meta['feedforward'] for r in records] == ['linear', 'ilc'] * len(names)
