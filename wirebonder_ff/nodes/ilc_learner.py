"""
ilc_learner: NOILC, the control-relevant Wiener fit and ILC-BF, driven by services.

Wraps :class:`wirebonder_ff.core.learning.FeedforwardLearner`. Trials run through
the controller: the learner sets the controller's ``feedforward.*`` parameters
through its parameter service, calls ``controller/start_trial`` and waits for
that trial on ``trial/record``. Services (std_srvs/Trigger, replies in YAML):

- ``~/run_ilc``: ``ilc.trials`` NOILC trials on the controller's current task;
  the per-trial rms error in the reply.
- ``~/fit_wiener``: the control-relevant fit on the last NOILC result: the
  paper's Wiener and linear fits, and every model of ``fit.candidates``, of
  which the best by cross-validation is applied to the controller (all its
  ``feedforward.*`` in one atomic set).
- ``~/run_ilc_bf``: ILC-BF relearning of theta (``ilc_bf.mode``: wiener with phi
  fixed at the fit, linear, or model: ``ilc_bf.model`` with its nonlinearity
  fixed); applies the final theta.
- ``~/reset``: forget the learned signals and parameters (the state file too).
- ``~/identify``: excitation trials through the controller, the nominal model
  fitted to them and set as this node's ``model.*`` parameters
  (:mod:`wirebonder_ff.nodes.identification_service`).

The learned state persists in ``state_dir`` (one file, written atomically after
every trial and every fit), so ``fit_wiener`` works after a ``kill -9`` and a
restart without new trials; a corrupt or foreign state file is reported, moved
aside, and the node starts clean.

Long calls run in their own executor thread (a reentrant callback group), so
the node keeps answering parameters, diagnostics and a concurrent call (which
is refused: one learning call at a time); progress goes to the log and to
``~/progress`` (std_msgs/String, YAML per trial).
"""

import math
import os
from pathlib import Path
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger
import yaml

from .controller_client import ControllerBackend
from .executors import run_node
from .identification_service import identify_call, robustness_summary
from .messages import publish_status, yaml_reply
from .parameters import check_overrides, declare_from_table, ParameterGuard
from ..core.feedforward import FeedforwardSpec
from ..core.learning import FeedforwardLearner, LearningError
from ..core.model_specs import controller_parameters, model_spec
from ..core.persistence import clear_state, load_state, move_aside, save_state, StateError
from ..core.state_context import check_learned_state
from ..learned_params import controller_key, FILE_NAME, write_spec_params
from ..processes import ILC_LEARNER
from ..recording import recorded

__all__ = ['IlcLearnerNode', 'main']


class IlcLearnerNode(Node):
    """The ILC learner node (see the module docstring)."""

    def __init__(self, name=ILC_LEARNER, **kwargs):
        super().__init__(name, **kwargs)
        # Parameters, the learner built from them, its persisted state.
        self.values = declare_from_table(self, 'ilc_learner')
        check_overrides(self, 'ilc_learner')
        ParameterGuard(self, 'ilc_learner', self.values, applied=self._on_applied)
        self.learner = FeedforwardLearner.from_parameters(self.values)
        self.backend = ControllerBackend(self, self.values['controller_name'],
                                         lambda: self.values['trial_timeout'])
        self._busy = threading.Lock()
        self.state = 'idle'
        self.last_error = ''
        self.state_file = self._state_path()
        self.state_check = []  # what differed from the loaded state's conditions
        self._state_reported = True
        self._state_unchecked = False
        self._load_state()
        # Publishers, services (long calls in a reentrant group), diagnostics.
        self.progress_pub = self.create_publisher(String, '~/progress', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        group = ReentrantCallbackGroup()
        for service, handler in (('run_ilc', self._run_ilc), ('fit_wiener', self._fit_wiener),
                                 ('run_ilc_bf', self._run_ilc_bf), ('reset', self._reset),
                                 ('identify', self._identify)):
            self.create_service(Trigger, f'~/{service}', self._guarded(service, handler),
                                callback_group=group)
        self.create_timer(1.0, self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info('ilc_learner ready')

    # -- parameters and the learned state ---------------------------------------------
    def _on_applied(self, changed):
        self.learner.apply_parameters(self.values)

    def _state_path(self):
        folder = self.values['state_dir']
        if not folder:
            ns = self.get_namespace().strip('/')
            folder = os.path.join(os.path.expanduser('~'), '.ros', 'wirebonder_ff', ns,
                                  self.get_name())
        return Path(folder) / 'learner_state.npz'

    def _load_state(self):
        try:
            loaded = load_state(self.state_file)
            if loaded is not None:
                try:
                    self.learner.restore(*loaded)
                except (AttributeError, KeyError, TypeError, ValueError) as err:
                    raise StateError(f'{self.state_file}: inconsistent content: {err}') from None
                self.get_logger().info(
                    f'learned state loaded from {self.state_file}: '
                    f'{len(self.learner.noilc_rms)} NOILC trials, '
                    f'fit {"yes" if self.learner.wiener else "no"}')
                self._state_unchecked = True  # against the controller at the first call
                self._note_state_check(check_learned_state(self.learner))
        except Exception as err:  # noqa: B902 - any unreadable state: set aside, start clean
            target = move_aside(self.state_file)
            self.learner.reset()
            self.last_error = f'state file refused and moved to {target}: {err}'
            self.get_logger().error(self.last_error + '; starting clean')

    def _note_state_check(self, lines):
        """Log what differs from the loaded state's conditions (diagnostics, next reply)."""
        for line in lines:
            self.get_logger().warning(f'learned state: {line}')
        if lines:
            self.state_check = self.state_check + list(lines)
            self._state_reported = False

    def _check_state(self):
        """Compare the loaded state with the controller's rate, feedback and task, once."""
        if self._state_unchecked:
            self._state_unchecked = False
            self._note_state_check(check_learned_state(
                self.learner, self.backend.sample_time, self.backend.gains,
                self.backend.current_task_id(), getattr(self.backend, 'delay_samples', None)))

    def _state_report(self):
        if self._state_reported:
            return {}
        self._state_reported = True
        return {'state_check': list(self.state_check)}

    def _save_state(self):
        try:
            save_state(self.state_file, *self.learner.state())
        except OSError as err:
            self.last_error = f'cannot save the learned state to {self.state_file}: {err}'
            self.get_logger().error(self.last_error)

    # -- services ---------------------------------------------------------------------
    def _guarded(self, service, handler):
        def call(request, response):
            if not self._busy.acquire(blocking=False):
                return yaml_reply(response, False, error=f'busy: {self.state} is running; '
                                  'one learning call at a time')
            self.state = service
            started = time.monotonic()
            try:
                fields = handler()
                fields['seconds'] = round(time.monotonic() - started, 3)
                fields.update(self._state_report())
                self.last_error = ''
                return yaml_reply(response, True, **fields)
            except Exception as err:  # noqa: B902 - a call must answer, whatever failed
                known = isinstance(err, (LearningError, ValueError))
                text = str(err) if known else f'{type(err).__name__}: {err}'
                self.last_error = text
                self.get_logger().error(f'{service} failed: {text}')
                for event in self.learner.events:
                    self.get_logger().warning(event)
                extra = {}
                if service == 'run_ilc':
                    extra = {'rms_error': [float(f'{v:.9g}') for v in self.learner.noilc_rms],
                             'events': list(self.learner.events)}
                return yaml_reply(response, False, error=text, **extra,
                                  **self._state_report())
            finally:
                self.state = 'idle'
                self._busy.release()
        return call

    def _progress(self, what, **fields):
        msg = String()
        msg.data = yaml.safe_dump({'call': what, **fields}, sort_keys=False,
                                  default_flow_style=True).strip()
        self.progress_pub.publish(msg)

    def _run_ilc(self):
        self.backend.refresh()
        self._check_state()
        trials = self.values['ilc.trials']

        def progress(j, rec):
            self.get_logger().info(f'NOILC trial {j + 1}/{trials}: rms error '
                                   f'{rec.rms_error:.4g} m')
            self._progress('run_ilc', trial=j + 1, of=trials, rms_error=rec.rms_error)
            self._save_state()

        try:
            with self._recorded('run_ilc') as backend:
                rms = self.learner.run_ilc(backend, trials, progress=progress)
        finally:
            self._save_state()
        for event in self.learner.events:
            self.get_logger().warning(event)
        peak = self.learner.feedforward
        return {'trials': trials, 'task_id': self.learner.task_id,
                'rms_error': [float(f'{v:.9g}') for v in rms], 'events': self.learner.events,
                'peak_feedforward': None if peak is None else float(abs(peak).max()),
                'learning_gain': [round(g, 4) for g in self.learner.learning_gains],
                'noise_rms': (None if self.learner.noise_rms is None
                              else float(f'{self.learner.noise_rms:.4g}')),
                **self.learner.learning_models()}

    def _fit_wiener(self):
        if self.learner.feedforward is None:
            raise LearningError('no NOILC data yet: call run_ilc first')
        self.backend.refresh()
        self._check_state()
        if self.learner.feedforward is None:
            raise LearningError('the loaded NOILC data does not hold here (see state_check): '
                                'call run_ilc first')
        fit = self.learner.fit(self.backend.sample_time, self.backend.gains,
                               self.backend.delay_samples)
        self._save_state()
        chosen = self.learner.chosen_feedforward()
        self._write_learned_params(chosen)
        self.backend.set_parameters(controller_parameters(chosen))
        lin = self.learner.linear
        return {'applied': True, 'wiener': {**fit.as_dict(), 'grid': fit.grid},
                'linear': lin.as_dict(),
                'phi_over_peak_noilc': fit.phi / float(abs(self.learner.feedforward).max()),
                **(self.learner.models.as_results() if self.learner.models else
                   {'models': {}, 'best_model': None,
                    'model_choice': {'criterion': self.learner.models_skipped}})}

    def _run_ilc_bf(self):
        self.backend.refresh()
        self._check_state()
        mode, trials = self.values['ilc_bf.mode'], self.values['ilc_bf.trials']

        def progress(j, theta, rec):
            self.get_logger().info(f'ILC-BF ({mode}) trial {j + 1}/{trials}: theta '
                                   f'{[round(float(t), 8) for t in theta]}, rms error '
                                   f'{rec.rms_error:.4g} m')
            self._progress('run_ilc_bf', trial=j + 1, of=trials, rms_error=rec.rms_error,
                           theta=[float(t) for t in theta])

        if mode == 'model':
            return self._run_model_ilc_bf(trials, progress)
        with self._recorded('run_ilc_bf') as backend:
            result = self.learner.run_ilc_bf(backend, trials, mode, progress=progress)
        self._save_state()
        fit = self.learner.wiener if mode == 'wiener' else self.learner.linear
        self._write_learned_params(FeedforwardSpec(
            'wiener' if math.isfinite(result.phi) else 'linear', theta=tuple(result.theta),
            phi=result.phi if math.isfinite(result.phi) else 1.0,
            preview_samples=fit.preview_samples))
        ff = {'feedforward.mode': 'wiener' if mode == 'wiener' else 'linear',
              'feedforward.theta': [float(v) for v in result.theta]}
        if mode == 'wiener':
            ff['feedforward.phi'] = float(result.phi)
        self.backend.set_parameters(ff)
        return {'mode': mode, 'task_id': self.backend.task_id,
                'theta': [float(v) for v in result.theta],
                'phi': float(result.phi) if math.isfinite(result.phi) else None,
                'thetas': result.thetas, 'rms_error': [float(f'{v:.9g}')
                                                       for v in result.rms_error]}

    def _run_model_ilc_bf(self, trials, progress):
        """ILC-BF of a fitted model (ilc_bf.model; empty: the best), applied when done."""
        fit = self.learner.model_fit(self.values['ilc_bf.model'])
        with self._recorded('run_ilc_bf') as backend:
            result = self.learner.run_ilc_bf(backend, trials, 'model', progress=progress,
                                             model=fit.spec.name)
        self._save_state()
        spec = model_spec(fit, result.theta)
        self._write_learned_params(spec)
        self.backend.set_parameters(controller_parameters(spec))
        return {'mode': 'model', 'model': fit.spec.name, 'task_id': self.backend.task_id,
                'bases': list(fit.spec.bases), 'nonlinearity': result.nonlinearity,
                'theta': [float(v) for v in result.theta], 'thetas': result.thetas,
                'rms_error': [float(f'{v:.9g}') for v in result.rms_error]}

    def _recorded(self, call):
        """Record the trials of one call as a new bag when recording.directory is set."""
        return recorded(self.backend, self.values['recording.directory'],
                        f'{self.get_name()}_{call}', self.values['recording.servo_streams'],
                        self.get_namespace())

    def _write_learned_params(self, spec):
        """Write learned_params.yaml (params-file form) of a spec next to the state file."""
        path = self.state_file.parent / FILE_NAME
        key = controller_key(self.get_namespace(), self.values['controller_name'])
        try:
            write_spec_params(path, spec, key)
            self.get_logger().info(f'learned parameters written to {path} ({key})')
        except (OSError, ValueError) as err:
            self.last_error = f'cannot write {path}: {err}'
            self.get_logger().error(self.last_error)

    def _identify(self):
        return identify_call(self)

    def _reset(self):
        self._state_unchecked = False
        self.learner.reset()
        clear_state(self.state_file)
        return {'reset': True, 'state_file': str(self.state_file)}

    # -- diagnostics ------------------------------------------------------------------
    def _publish_diagnostics(self):
        lr = self.learner
        level = DiagnosticStatus.WARN if self.last_error or not self._state_reported \
            else DiagnosticStatus.OK
        values = {'state': self.state, 'noilc_trials': len(lr.noilc_rms),
                  'last_rms_error': lr.noilc_rms[-1] if lr.noilc_rms else '',
                  'fitted': lr.wiener is not None,
                  'phi': lr.wiener.phi if lr.wiener is not None else '',
                  'best_model': lr.models.best if lr.models is not None else '',
                  'bad_records': self.backend.bad_records, 'last_error': self.last_error,
                  'state_check': '; '.join(self.state_check)}
        robustness = robustness_summary(lr)
        if robustness is not None and 'margin' in robustness:
            values['robustness_margin'] = robustness['margin']
        publish_status(self, self.diag_pub, 'learning', level, self.last_error or self.state,
                       values)


def main(args=None):
    """Run the ILC learner node."""
    return run_node(IlcLearnerNode, args, background=True)


if __name__ == '__main__':
    raise SystemExit(main())
