"""Lint the package with ament_flake8 (99 columns, single quotes)."""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

ROOT = Path(__file__).resolve().parents[1]
# Explicit paths, so .venv, build/, install/, log/ and results/ are never scanned.
PATHS = [str(ROOT / p) for p in ('wirebonder_ff', 'test', 'launch', 'scripts', 'setup.py')
         if (ROOT / p).exists()]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=PATHS)
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
