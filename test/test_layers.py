"""The package's layers point only down: the subpackage order is declared once, here.

Every module of ``ctrl_world_ros/`` is parsed with ``ast``; every import counts (module
level, inside functions, under ``TYPE_CHECKING``). A subpackage may import itself and the
subpackages below it in :data:`LAYERS`, never one above it; only the ROS shells (``ros/``
and ``cli/``) import rclpy, ROS message packages or ``ctrl_world_ros.ros``; and the
policies and their evaluation import without MuJoCo (an optional extra).
"""

import ast
from pathlib import Path
import subprocess
import sys
from typing import Iterator, List, Tuple

import pytest

PACKAGE = 'ctrl_world_ros'
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE

LAYERS = (
    'robot', 'bag', 'data', 'model', 'rollout', 'sim', 'policies', 'evaluation', 'training',
    'improvement', 'launching', 'ros', 'cli',
)
"""The subpackages of ctrl_world_ros, bottom to top."""

ROS_SHELLS = ('ros', 'cli')
"""The only subpackages that may import rclpy, ``*_msgs`` packages or ctrl_world_ros.ros."""

ROS_PACKAGES = ('rclpy', 'builtin_interfaces', 'rosidl_runtime_py', 'launch', 'launch_ros')
"""ROS Python packages besides the ``*_msgs`` message packages."""

MUJOCO_FREE_LAYERS = ('policies', 'evaluation')
"""Subpackages whose every module must import without MuJoCo."""


PENDING_MUJOCO: frozenset = frozenset()
"""Modules that still load MuJoCo. Strict, as above."""


def modules() -> Iterator[Tuple[Path, Tuple[str, ...]]]:
    """Yield (file, dotted module name parts) of every module of the package."""
    for path in sorted(PACKAGE_DIR.rglob('*.py')):
        parts = (PACKAGE,) + path.relative_to(PACKAGE_DIR).with_suffix('').parts
        yield path, parts[:-1] if parts[-1] == '__init__' else parts


def imports(path: Path, name: Tuple[str, ...]) -> Iterator[Tuple[int, str]]:
    """Yield (line, absolute module name) of every import in the file."""
    package = name if path.name == '__init__.py' else name[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                module = '.'.join(base + ((node.module,) if node.module else ()))
            else:
                module = node.module
            yield node.lineno, module
            for alias in node.names:  # 'from ctrl_world_ros import ros' imports a subpackage
                if module == PACKAGE:
                    yield node.lineno, f'{PACKAGE}.{alias.name}'


def layer(name: Tuple[str, ...]) -> str:
    """Return the subpackage of a module ('' for the package's top-level modules)."""
    return name[1] if len(name) > 2 or (len(name) == 2 and name[1] in LAYERS) else ''


def where(path: Path, line: int, module: str) -> str:
    """Return 'file:line imports module' for a failure message."""
    return f'{path.relative_to(PACKAGE_DIR.parent)}:{line} imports {module}'


def test_every_subpackage_has_a_layer():
    found = sorted(p.name for p in PACKAGE_DIR.iterdir()
                   if p.is_dir() and (p / '__init__.py').is_file())
    assert sorted(LAYERS) == found, 'declare every subpackage of ctrl_world_ros in LAYERS'


def test_imports_point_only_down():
    upward: List[str] = []
    for path, name in modules():
        own = layer(name)
        for line, module in imports(path, name):
            parts = module.split('.')
            if parts[0] != PACKAGE or len(parts) < 2 or parts[1] not in LAYERS:
                continue
            if own and LAYERS.index(parts[1]) > LAYERS.index(own):
                upward.append((path, line, module, own))
    found = [f'{where(path, line, module)} ({own} -> {module.split(".")[1]}: upward)'
             for path, line, module, own in upward]
    assert not found, 'imports from a lower layer to a higher one:\n' + '\n'.join(found)


def test_only_the_ros_shells_import_ros():
    found: List[str] = []
    for path, name in modules():
        if layer(name) in ROS_SHELLS:
            continue
        for line, module in imports(path, name):
            top = module.split('.')[0]
            if top in ROS_PACKAGES or top.endswith('_msgs') \
                    or module == f'{PACKAGE}.ros' or module.startswith(f'{PACKAGE}.ros.'):
                found.append(where(path, line, module))
    assert not found, (f'ROS imports outside {ROS_SHELLS}:\n' + '\n'.join(found))


MUJOCO_PROBE = """
import sys
import traceback


class Probe:
    first = None

    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] == 'mujoco' and Probe.first is None:
            Probe.first = ''.join(traceback.format_stack()[:-1])
        return None


sys.meta_path.insert(0, Probe())
import {module}
if 'mujoco' in sys.modules:
    print(Probe.first)
    sys.exit(1)
"""
"""Imports a module and prints where mujoco was first imported, if it was."""


def mujoco_free_modules() -> List[str]:
    """Return the dotted names of every module of :data:`MUJOCO_FREE_LAYERS`."""
    return ['.'.join(name) for _, name in modules() if layer(name) in MUJOCO_FREE_LAYERS]


@pytest.mark.parametrize('module', mujoco_free_modules())
def test_imports_without_mujoco(module):
    result = subprocess.run([sys.executable, '-c', MUJOCO_PROBE.format(module=module)],
                            capture_output=True, text=True, timeout=300)
    if module in PENDING_MUJOCO:
        assert result.returncode == 1, (
            f'{module} imports without mujoco now: remove it from PENDING_MUJOCO '
            f'{result.stderr[-2000:]}')
        return
    assert result.returncode == 0, (
        f'importing {module} loads mujoco; first imported from:\n{result.stdout}'
        f'{result.stderr[-2000:]}')
