"""ament_pep257 over all sources; the package's public API must be documented.

The pep257 convention is used rather than ament's preset: ament's preset forbids
google-style ``Args:`` sections and wants multi-line summaries on the second line.
"""

from pathlib import Path

from ament_pep257.main import main
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

MAGIC_AND_INIT = ['D105', 'D107']
ALL_MISSING_DOCSTRINGS = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107']


@pytest.mark.linter
def test_pep257_package_public_api():
    argv = [str(REPO_ROOT / 'ctrl_world_ros'), '--convention', 'pep257',
            '--add-ignore', *MAGIC_AND_INIT]
    assert main(argv=argv) == 0, 'pep257 problems: see the captured output above'


@pytest.mark.linter
def test_pep257_tests_and_benchmarks():
    paths = [str(REPO_ROOT / name) for name in ('test', 'bench') if (REPO_ROOT / name).exists()]
    argv = [*paths, '--convention', 'pep257', '--add-ignore', *ALL_MISSING_DOCSTRINGS]
    assert main(argv=argv) == 0, 'pep257 problems: see the captured output above'
