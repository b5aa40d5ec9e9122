"""Check docstrings with ament_pep257 (ament convention)."""

from pathlib import Path

from ament_pep257.main import main
import pytest

ROOT = Path(__file__).resolve().parents[1]
# Explicit paths, so .venv, build/, install/, log/ and results/ are never scanned.
PATHS = [str(ROOT / p) for p in ('wirebonder_ff', 'test', 'launch', 'setup.py')
         if (ROOT / p).exists()]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=PATHS)
    assert rc == 0, 'Found code style errors / warnings'
