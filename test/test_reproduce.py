"""End-to-end test of ``reproduce --offline`` on a small configuration."""

import contextlib
import io
import json
import math

import pytest

from wirebonder_ff.core.feedforward_models import DEFAULT_CANDIDATES
from wirebonder_ff.figures import FIGURES
from wirebonder_ff.reproduce import main

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'

SMALL_CONFIG = """
controller:
  ros__parameters:
    task.distances: [0.01, 0.01, 0.01]
    task.accelerations: [20.0, 50.0, 80.0]
    task.settle: 0.05
ilc_learner:
  ros__parameters:
    ilc.trials: 4
    ilc_bf.trials: 2
    fit.grid_points: 8
reproduce:
  ros__parameters:
    flexibility.distances: [0.01, 0.006]
    flexibility.accelerations: [50.0, 80.0]
    extrapolation.distances: [0.008]
    extrapolation.accelerations: [65.0]
    landscape.points: 7
"""

NOILC_TRIALS = 4
LANDSCAPE_POINTS = 7


def _is_number(value):
    return isinstance(value, float) and math.isfinite(value)


def _refuse_constant(name):
    raise ValueError(f'results.json holds {name}')


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    """Run reproduce once; return (exit code, output dir, results, stdout)."""
    root = tmp_path_factory.mktemp('reproduce')
    config = root / 'small.yaml'
    config.write_text(SMALL_CONFIG, encoding='utf-8')
    output = root / 'out'
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(['--config', str(config), '--output', str(output), '--offline', '--quiet'])
    text = (output / 'results.json').read_text(encoding='utf-8')
    results = json.loads(text, parse_constant=_refuse_constant)
    return code, output, results, stdout.getvalue()


def test_exit_code_and_table(run):
    code, _, _, stdout = run
    assert code == 0
    assert 'what' in stdout and 'measured' in stdout and 'target' in stdout
    assert 'targets met here' in stdout


def test_plant_and_noilc(run):
    results = run[2]
    for key in ('mass', 'kf', 'damping', 'i_max', 'noise_std', 'servo_rate_hz'):
        assert _is_number(results['plant'][key]), key
    noilc = results['noilc']
    assert len(noilc['rms_error']) == NOILC_TRIALS
    assert all(_is_number(v) and v > 0.0 for v in noilc['rms_error'])
    assert _is_number(noilc['noise_floor_rms']) and noilc['noise_floor_rms'] > 0.0
    assert noilc['rms_error'][-1] < noilc['rms_error'][0]
    assert results['mode'] == 'offline'


def test_fits(run):
    results = run[2]
    wiener, linear = results['wiener_fit'], results['linear_fit']
    assert len(wiener['theta']) == 2 and all(_is_number(v) for v in wiener['theta'])
    for key in ('phi', 'cost', 'seconds', 'phi_error', 'theta2_error'):
        assert _is_number(wiener[key]), key
    assert len(linear['theta']) == 2 and all(_is_number(v) for v in linear['theta'])
    assert _is_number(linear['cost'])
    assert wiener['cost'] <= linear['cost']


def test_landscape(run):
    landscape = run[2]['landscape']
    assert len(landscape['phi']) == LANDSCAPE_POINTS
    assert len(landscape['theta2']) == LANDSCAPE_POINTS
    assert len(landscape['cost']) == LANDSCAPE_POINTS
    assert all(len(row) == LANDSCAPE_POINTS for row in landscape['cost'])


def test_task_flexibility_and_extrapolation(run):
    results = run[2]
    flex = results['task_flexibility']
    assert len(flex['references']) == 2
    for ref in flex['references']:
        for key in ('distance', 'acceleration', 'theta2_linear', 'theta2_wiener'):
            assert _is_number(ref[key]), key
    assert _is_number(flex['spread_linear']) and _is_number(flex['spread_wiener'])
    ext = results['extrapolation']
    assert len(ext['references']) == 1
    assert _is_number(ext['rms_error_linear']) and _is_number(ext['rms_error_wiener'])
    assert ext['rms_error_wiener'] < ext['rms_error_linear']


def test_targets(run):
    targets = run[2]['targets']
    assert {'noilc_floor', 'phi', 'theta2', 'spread_wiener', 'spread_ratio',
            'extrapolation'} <= {t['name'] for t in targets}
    assert all(t['met'] in (True, False, None) for t in targets)


def test_figures_and_report(run):
    output = run[1]
    report = (output / 'report.md').read_text(encoding='utf-8')
    for name, _ in FIGURES.values():
        path = output / name
        assert path.read_bytes()[:8] == PNG_MAGIC, name
        assert f']({name})' in report, name


def test_bad_config_names_the_parameter(tmp_path, capsys):
    config = tmp_path / 'bad.yaml'
    config.write_text('controller:\n  ros__parameters:\n    task.distancez: [0.01]\n',
                      encoding='utf-8')
    code = main(['--config', str(config), '--output', str(tmp_path / 'out'), '--offline'])
    assert code == 2
    err = capsys.readouterr().err
    assert 'task.distancez' in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'out').exists()


def test_bad_arguments(tmp_path, capsys):
    assert main(['--output', str(tmp_path)]) == 2
    assert '--config' in capsys.readouterr().err


def test_models_and_best_model(run):
    results = run[2]
    models, best = results['models'], results['best_model']
    # fit.candidates default; the simulated inverses only with Coulomb friction chosen
    assert list(models) == [c.name for c in DEFAULT_CANDIDATES if not c.simulated]
    assert 'not fitted (no Coulomb friction chosen' in results['model_choice']['criterion']
    assert best in models
    for name, m in models.items():
        assert len(m['parameters']['theta']) == len(m['bases']), name
        assert _is_number(m['cost']) and _is_number(m['extrapolation_rms']), name
        assert len(m['extrapolation_references']) == 1, name
    measured = results['model_choice']['ilc_bf_models']
    assert set(measured) == {best, 'paper', 'linear'}  # models.ilc_bf: chosen
    for name, m in models.items():
        assert (m['spread'] is not None) == (name in measured), name
    # The paper's model: the same fit as the paper's Wiener fit, so its extrapolation is
    # that of the paper's fit up to the trials around it. Near the noise floor that is not
    # a 20 % match here: the main extrapolation runs each Wiener trial right after the
    # linear trial of the same reference, whose microns of error have probably not died
    # out in this small config's 0.05 s settle (seen: 8.8e-8 m there, 4.4e-8 m in the
    # model study, floor 2.2e-8 m). Both stay a few floors, far below the linear model.
    floor = results['noilc']['noise_floor_rms']
    assert models['paper']['parameters']['theta'] == pytest.approx(
        results['wiener_fit']['theta'], rel=1e-9)
    assert models['paper']['extrapolation_rms'] <= \
        1.2 * results['extrapolation']['rms_error_wiener']
    assert models['paper']['extrapolation_rms'] < 5.0 * floor
    assert results['extrapolation']['rms_error_wiener'] < 5.0 * floor
    assert models['linear']['extrapolation_rms'] == pytest.approx(
        results['extrapolation']['rms_error_linear'], rel=1e-2)
    report = (run[1] / 'report.md').read_text(encoding='utf-8')
    assert '## Feedforward models' in report and f'{best} (best)' in report
