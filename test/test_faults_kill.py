"""
kill -9 of a node: nothing learned is lost, the others keep running, no call hangs.

The three executables run as separate lockstep processes; the test sends SIGKILL to one
of them by its pid (the process the harness started; the ROS wheels re-exec the
interpreter in place, so the pid is the node's).

- learner killed in the middle of run_ilc (while a trial runs): the controller finishes
  that trial; the restarted learner (same ``state_dir``) loads the persisted state and
  run_ilc works; killed again after learning and the fit: the restarted learner fits
  again from the persisted NOILC signal, without a new trial, to the same result;
- plant killed mid-trial: the controller's stall watchdog (``stall_timeout``) aborts the
  trial, run_ilc fails with the reason within a bounded time;
- controller killed mid-run: run_ilc fails with a reason within ``trial_timeout`` plus
  a few seconds; reset while idle clears the state file (fit_wiener fails afterwards);
- controller killed in realtime: after ``command_timeout`` the plant's amplifier is
  off and its dynamic brake stops the stage within a millimetre or so (no run-away).
"""

import contextlib
import os
import signal
import time

from node_client import (config_dict, node_command, node_set, NodeClient, SHORT_TASK,
                         write_config)
import pytest
from ros_harness import launched, ros_context
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from test_faults_encoder import collect_records
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.nodes.messages import servo_qos

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# One move with a longer rest at the end: a trial takes about a second in lockstep, so
# a kill lands in the middle of one.
LONG_TRIAL = dict(SHORT_TASK, **{'task.settle': 0.4})


def kill9(proc):
    """SIGKILL the process by its pid and reap it."""
    os.kill(proc.pid, signal.SIGKILL)
    proc.popen.wait(timeout=10.0)
    assert proc.returncode == -signal.SIGKILL


def wait_in_trial(client, reference, count, timeout=30.0):
    """Wait until the controller streams trial samples (``reference``) beyond ``count``."""
    assert client.spin_until(lambda: len(reference) > count + 20, timeout), client.logs()


@contextlib.contextmanager
def restarted_learner(ros, params, ros_args=()):
    """
    Start the learner again (same params file, so the same state_dir).

    Yields a NodeClient of a new rclpy context on the same domain, and the process: a
    client that was matched with the killed learner still counts that server as
    available (DDS keeps a peer killed by SIGKILL until its lease expires, ~20 s) and
    sends its request to it only; a new participant never learns of the dead one.
    """
    with ros_context(domain_id=ros.domain_id) as session:
        with launched([node_command('ilc_learner', params, ros_args)], session.env,
                      names=['ilc_learner_restarted']) as (proc,):
            client = NodeClient(session, procs=[proc])
            client.wait_for_nodes(['ilc_learner'])
            yield client, proc


@pytest.mark.timeout(120)
def test_learner_kill9_mid_run_and_after_learning_loses_nothing(tmp_path):
    data = config_dict(learner={'ilc.trials': 4}, task=LONG_TRIAL)
    params = write_config(tmp_path / 'params.yaml', data)
    state = tmp_path / 'params_learner_state' / 'learner_state.npz'
    with ros_context() as ros:
        with node_set(ros, params) as (client, procs):
            plant, controller, learner = procs
            records = client.collect_records()
            progress = client.collect(String, 'ilc_learner/progress')
            reference = client.collect(Float64, 'reference')
            running = client.trigger_async('ilc_learner/run_ilc')
            # Kill during the second trial (the first one's update is persisted).
            assert client.spin_until(lambda: len(progress) >= 1, 30.0), client.logs()
            wait_in_trial(client, reference, len(reference))
            kill9(learner)
            assert not running.done()
            # The controller finishes the trial it was running.
            assert client.spin_until(lambda: len(records) >= 2, 10.0), client.logs()
            second = records[1]
            assert second.meta['trial_id'] == 2 and not second.meta['aborted'], second.meta
            assert second.signals.shape[1] == second.meta['samples']
            assert plant.running() and controller.running(), client.logs()
            assert state.exists()
            assert not list(state.parent.glob('*.tmp')), list(state.parent.iterdir())

            # Restart: the persisted state loads; run_ilc (two trials) works.
            with restarted_learner(ros, params, ['-p', 'ilc.trials:=2']) as (fresh, again):
                again.wait_for_output('learned state loaded', 30.0)
                ok, reply = fresh.trigger('ilc_learner/run_ilc', timeout=60.0)
                assert ok, f'{reply}\n{fresh.logs()}'
                assert len(reply['rms_error']) == 2
                ok, fit = fresh.trigger('ilc_learner/fit_wiener', timeout=60.0)
                assert ok, fit
                kill9(again)  # idle, after learning and fitting
            assert client.spin_until(lambda: len(records) >= 4, 10.0)
            trials_before = len(records)

            # Restart again: the fit runs on the persisted NOILC signal, no new trial.
            with restarted_learner(ros, params) as (fresh, third):
                third.wait_for_output('learned state loaded.*2 NOILC trials, fit yes', 30.0)
                ok, refit = fresh.trigger('ilc_learner/fit_wiener', timeout=60.0)
                assert ok, f'{refit}\n{fresh.logs()}'
                applied = fresh.get_parameters('controller', ['feedforward.mode',
                                                              'feedforward.theta'])
            client.spin_for(0.3)
            assert len(records) == trials_before, [r.meta['trial_id'] for r in records]
            assert plant.running() and controller.running(), client.logs()
    assert refit['wiener']['theta'] == pytest.approx(fit['wiener']['theta'], rel=1e-9)
    assert refit['wiener']['phi'] == pytest.approx(fit['wiener']['phi'], rel=1e-9)
    assert applied['feedforward.mode'] == 'wiener'
    assert applied['feedforward.theta'] == pytest.approx(refit['wiener']['theta'], rel=1e-12)
    print('records', [r.meta['trial_id'] for r in records], 'fit', fit['wiener']['theta'],
          fit['wiener']['phi'])


@pytest.mark.timeout(90)
def test_plant_kill9_mid_trial_stall_aborts_and_run_ilc_fails_in_bounded_time(tmp_path):
    stall, trial_timeout = 1.0, 5.0
    data = config_dict(controller={'stall_timeout': stall, 'diagnostics_period': 0.2},
                       learner={'ilc.trials': 3, 'trial_timeout': trial_timeout},
                       task=LONG_TRIAL)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params) as (client, procs):
            plant, controller, learner = procs
            records, refused = collect_records(client)
            reference = client.collect(Float64, 'reference')
            running = client.trigger_async('ilc_learner/run_ilc')
            wait_in_trial(client, reference, 0)
            kill9(plant)
            killed = time.monotonic()
            response = client.result(running, timeout=trial_timeout + 10.0, what='run_ilc')
            elapsed = time.monotonic() - killed
            assert client.spin_until(lambda: records, 5.0)
            assert controller.running() and learner.running(), client.logs()
            # Again, with the plant gone: the trial never gets a sample.
            started = time.monotonic()
            ok, again = client.trigger('ilc_learner/run_ilc', timeout=trial_timeout + 10.0)
            elapsed_again = time.monotonic() - started
            # Both still serve: the learner refuses a fit (no data), quickly.
            ok_fit, reply = client.trigger('ilc_learner/fit_wiener', timeout=10.0)
            assert not ok_fit and 'run_ilc' in reply['error'], reply
            assert controller.running() and learner.running(), client.logs()
    assert not response.success, response.message
    assert 'aborted' in response.message and 'stalled' in response.message, response.message
    assert elapsed <= stall + 3.0, elapsed
    record = records[0]
    assert record.meta['aborted'] and 'stalled' in record.meta['abort_reason'], record.meta
    assert 0 < record.meta['samples_run'] < record.meta['samples'], record.meta
    # What really happens the second time: the stalled trial has no sample, its record
    # is refused (see test_faults_encoder), the learner waits out trial_timeout.
    assert not ok and 'plant' in again['error'], again
    assert elapsed_again <= trial_timeout + 5.0, elapsed_again
    print(f'run_ilc failed {elapsed:.2f} s after the kill: {response.message}; again '
          f'{elapsed_again:.2f} s: {again["error"]}; refused records {refused}')


@pytest.mark.timeout(90)
def test_reset_clears_state_and_controller_kill9_fails_run_ilc_in_bounded_time(tmp_path):
    trial_timeout = 5.0
    data = config_dict(learner={'ilc.trials': 2, 'trial_timeout': trial_timeout})
    params = write_config(tmp_path / 'params.yaml', data)
    state = tmp_path / 'params_learner_state' / 'learner_state.npz'
    with ros_context() as ros:
        with node_set(ros, params) as (client, procs):
            plant, controller, learner = procs
            ok, reply = client.trigger('ilc_learner/run_ilc')
            assert ok, reply
            assert state.exists()
            ok, reply = client.trigger('ilc_learner/reset')
            assert ok and reply['reset'] is True, reply
            assert not state.exists(), list(state.parent.iterdir())
            ok, reply = client.trigger('ilc_learner/fit_wiener')
            assert not ok and 'run_ilc' in reply['error'], reply

            # The controller disappears while run_ilc runs.
            client.set_ok('controller', {'task.settle': 0.4})
            reference = client.collect(Float64, 'reference')
            running = client.trigger_async('ilc_learner/run_ilc')
            wait_in_trial(client, reference, 0)
            kill9(controller)
            killed = time.monotonic()
            response = client.result(running, timeout=trial_timeout + 20.0, what='run_ilc')
            elapsed = time.monotonic() - killed
            assert plant.running() and learner.running(), client.logs()
            ok, reply = client.trigger('ilc_learner/reset', timeout=10.0)
            assert ok, reply
    assert not response.success, response.message
    assert 'trial' in response.message and 'timeout' in response.message, response.message
    assert elapsed <= trial_timeout + 5.0, elapsed
    print(f'run_ilc failed {elapsed:.2f} s after the controller was killed: '
          f'{response.message}')


@pytest.mark.timeout(60)
def test_realtime_plant_does_not_run_away_when_the_controller_dies(tmp_path):
    common = {'mode': 'realtime', 'servo_rate_hz': 1000.0}
    gains = design_pid(0.9, 15.0, 30.0)
    controller = dict(common, **{'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                                 'feedback.kd': gains.kd, 'feedback.tau': gains.tau,
                                 'error_limit': 0.01, 'task.settle': 0.5})
    params = write_config(tmp_path / 'params.yaml',
                          config_dict(plant=common, controller=controller))
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            positions = client.collect(JointState, 'encoder', servo_qos('realtime'),
                                       lambda msg: msg.position[0])
            client.spin_for(1.0)
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply
            client.spin_for(0.04)  # into the first move
            kill9(procs[1])
            count = len(positions)
            client.spin_for(1.0)
            assert procs[0].running()
            logs = client.logs()
    assert len(positions) > count + 100
    # Killed 40 ms into a 10 mm move (about 0.2 m/s): 50 ms of the last command, then
    # the brake (time constant m / (d + brake) = 6 ms). Without the brake the stage
    # coasts at its damping time constant of 0.3 s, some 6 cm.
    tail = positions[count:]
    assert max(abs(y) for y in tail) < 0.02, (max(abs(y) for y in tail), tail[::50], logs)
    assert abs(tail[-1] - tail[-50]) < 1e-6, 'the stage has not come to rest'
    print(f'controller killed at y = {tail[0] * 1e3:.2f} mm: max |y| afterwards '
          f'{max(abs(y) for y in tail) * 1e3:.2f} mm, at rest at {tail[-1] * 1e3:.2f} mm')


@pytest.mark.timeout(180)
def test_a_restarted_controller_serves_the_learner_again(tmp_path):
    # kill -9 leaves the dead controller's services matched in the learner's clients
    # until the DDS lease runs out (~20 s); the learner must reach the new one at once.
    data = config_dict(learner={'ilc.trials': 1, 'trial_timeout': 10.0})
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'ilc_learner')) as (client, procs):
            with launched([node_command('controller', params)], ros.env,
                          names=['controller']) as (first,):
                client.wait_for_nodes(['controller'])
                ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
                assert ok, f'{reply}\n{client.logs()}'
                kill9(first)
            with launched([node_command('controller', params)], ros.env,
                          names=['controller_restarted']) as (second,):
                client.wait_for_nodes(['controller'])
                started = time.monotonic()
                ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
                elapsed = time.monotonic() - started
                assert ok, f'{reply}\n{client.logs()}\n{second.log}'
                assert all(p.running() for p in procs) and second.running()
    assert elapsed < 15.0, elapsed  # not the ~20 s lease of the dead controller
    print(f'run_ilc through the restarted controller took {elapsed:.1f} s')
