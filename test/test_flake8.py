"""ament_flake8 (99 columns, single quotes, google import order) over all Python sources.

The configuration is ament's, plus ``ctrl_world_ros`` as the application import group
(``[flake8]`` in setup.cfg).
"""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
CHECKED = ['ctrl_world_ros', 'test', 'bench', 'setup.py']


@pytest.mark.linter
def test_flake8():
    paths = [str(REPO_ROOT / name) for name in CHECKED if (REPO_ROOT / name).exists()]
    config = str(REPO_ROOT / 'setup.cfg')
    rc, errors = main_with_errors(argv=['--config', config, *paths])
    assert rc == 0, f'flake8 found {len(errors)} problem(s):\n' + '\n'.join(errors)
