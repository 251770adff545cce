"""Structured perturbations of imagined rollouts: instruction paraphrases, initial arm states.

The paper's improvement loop diversifies the rollouts of one task two ways, and so does
this module:

- **instruction rephrasing**: :func:`template_paraphrases` (built in: phrase swaps of the
  simulator tasks' wording, e.g. "put" -> "place", "in the bowl" -> "into the bowl", and
  polite frames such as "please ..."), a user's list (:func:`load_paraphrase_file`, JSON
  ``{"instruction": ["paraphrase", ...]}``) and a command hook
  (:func:`command_paraphrases`: a program the user runs, e.g. their own LLM, reads the
  instruction on stdin and prints one paraphrase per line);
- **random initial arm states**: :func:`random_arm_target` draws joint positions near the
  start pose (within the arm's limits), reached by a linear joint-space motion imagined in
  the world model before the policy takes over.

:class:`Paraphraser` combines the sources (deduplicated, the original first) and caches
them per instruction; :func:`plan_perturbations` draws the perturbations of one
(task, seed) from a seeded generator, so a resumed run draws the same ones.
"""

from dataclasses import dataclass
import json
import os
from pathlib import Path
import re
import shlex
import subprocess
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ctrl_world_ros.robot.description import ARM_DOF
from ctrl_world_ros.robot.validation import check_range

PathLike = Union[str, Path]

PHRASE_SWAPS: Tuple[Tuple[str, Tuple[str, ...]], ...] = (
    ('put', ('place', 'move', 'set')),
    ('place', ('put', 'move')),
    ('pick up', ('grab', 'take')),
    ('stack', ('put', 'place')),
    ('push', ('slide', 'shove')),
    ('slide', ('push', 'move')),
    ('in the bowl', ('into the bowl', 'inside the bowl')),
    ('into the bowl', ('in the bowl', 'inside the bowl')),
    ('on the towel', ('onto the towel', 'on top of the towel')),
    ('onto the towel', ('on the towel',)),
    ('on top of', ('onto', 'on')),
    ('onto the orange square', ('into the orange square', 'onto the orange marker')),
    ('block', ('cube',)),
)
"""Whole-word phrase -> replacements the built-in paraphraser may use (one at a time)."""

FRAMES = ('please {}', 'could you {}', '{} please', 'now {}', 'go ahead and {}')
"""Polite frames wrapped around an instruction (or around one of its phrase swaps)."""

COMMAND_TIMEOUT_S = 60.0
"""Default time a paraphrase command may take for one instruction, s."""


def _normalise(text: str) -> str:
    return ' '.join(str(text).strip().split())


def template_paraphrases(instruction: str) -> Tuple[str, ...]:
    """Return built-in paraphrases of ``instruction`` (never the instruction itself).

    Each phrase of :data:`PHRASE_SWAPS` found as whole words is swapped for each of its
    replacements (one swap per paraphrase), then every result and the instruction are put
    in each of :data:`FRAMES`. Deterministic order, no duplicates.
    """
    base = _normalise(instruction).lower()
    if not base:
        return ()
    swapped = []
    for phrase, replacements in PHRASE_SWAPS:
        pattern = re.compile(rf'\b{re.escape(phrase)}\b')
        if pattern.search(base):
            swapped.extend(pattern.sub(replacement, base, count=1)
                           for replacement in replacements)
    variants = [base] + swapped
    framed = [frame.format(text) for frame in FRAMES for text in variants]
    return tuple(item for item in dict.fromkeys(swapped + framed) if item != base)


def load_paraphrase_file(path: PathLike) -> Dict[str, Tuple[str, ...]]:
    """Read a user's paraphrase list: JSON ``{"instruction": ["paraphrase", ...]}``.

    Keys are matched case- and space-insensitively.

    Raises:
        ValueError: the file cannot be read, is not JSON or has the wrong shape.

    """
    try:
        data = json.loads(Path(path).read_text(encoding='utf-8'))
    except OSError as error:
        raise ValueError(f'cannot read the paraphrase file {path}: {error}') from error
    except json.JSONDecodeError as error:
        raise ValueError(f'{path}: the paraphrase file is not JSON ({error})') from error
    if not isinstance(data, dict):
        raise ValueError(f'{path}: the paraphrase file must hold an object '
                         '{"instruction": ["paraphrase", ...]}')
    table = {}
    for key, values in data.items():
        if isinstance(values, str) or not isinstance(values, list) \
                or not all(isinstance(value, str) for value in values):
            raise ValueError(f'{path}: paraphrases of {key!r} must be a list of strings, '
                             f'got {values!r}')
        table[_normalise(key).lower()] = tuple(_normalise(value) for value in values
                                               if _normalise(value))
    return table


def command_paraphrases(command: str, instruction: str, count: int,
                        timeout_s: float = COMMAND_TIMEOUT_S) -> Tuple[str, ...]:
    """Ask the user's command for paraphrases of ``instruction``.

    The command (split like a shell does, run without a shell) gets the instruction on
    stdin and ``CTRL_WORLD_PARAPHRASES=<count>`` in its environment, and prints one
    paraphrase per line on stdout (blank lines ignored; at most ``count`` kept).

    Raises:
        RuntimeError: the command cannot start, times out or exits non-zero (its stderr's
            end is quoted).

    """
    arguments = shlex.split(command)
    if not arguments:
        raise ValueError('the paraphrase command is empty')
    environment = dict(os.environ, CTRL_WORLD_PARAPHRASES=str(count))
    try:
        result = subprocess.run(arguments, input=instruction, capture_output=True, text=True,
                                timeout=timeout_s, env=environment)
    except OSError as error:
        raise RuntimeError(f'paraphrase command {command!r} cannot start: {error}') from error
    except subprocess.TimeoutExpired as error:
        raise RuntimeError(f'paraphrase command {command!r} took longer than {timeout_s:g} '
                           f's for {instruction!r}') from error
    if result.returncode != 0:
        tail = result.stderr.strip()[-400:]
        raise RuntimeError(f'paraphrase command {command!r} exited {result.returncode} for '
                           f'{instruction!r}: {tail}')
    lines = [_normalise(line) for line in result.stdout.splitlines()]
    return tuple(dict.fromkeys(line for line in lines if line))[:count]


@dataclass(frozen=True)
class ParaphraseConfig:
    """Where paraphrases come from.

    Attributes:
        templates: use :func:`template_paraphrases`.
        file: a user's paraphrase list (see :func:`load_paraphrase_file`), or None.
        command: a user's paraphrase command (see :func:`command_paraphrases`), or None.
        command_count: paraphrases asked of the command per instruction.
        command_timeout_s: time the command may take per instruction, s.

    """

    templates: bool = True
    file: Optional[str] = None
    command: Optional[str] = None
    command_count: int = 8
    command_timeout_s: float = COMMAND_TIMEOUT_S

    def __post_init__(self) -> None:
        """Validate the fields (the file must exist; the command must not be blank)."""
        if self.file is not None and not Path(self.file).is_file():
            raise ValueError(f'paraphrase file {self.file!r} does not exist')
        if self.command is not None and not shlex.split(self.command):
            raise ValueError('the paraphrase command is empty')
        if isinstance(self.command_count, bool) or not isinstance(self.command_count, int) \
                or self.command_count < 1:
            raise ValueError(f'command_count must be an integer >= 1, got '
                             f'{self.command_count!r}')
        if not self.command_timeout_s > 0:
            raise ValueError(f'command_timeout_s must be > 0, got {self.command_timeout_s!r}')


class Paraphraser:
    """All paraphrases of an instruction from the configured sources, cached.

    Order: the user's list, then the command's lines, then the built-in templates; the
    original instruction is never among them.
    """

    def __init__(self, config: ParaphraseConfig = ParaphraseConfig()) -> None:
        """Read the user's list now (a bad file fails here, not mid-run)."""
        self._config = config
        self._table: Mapping[str, Tuple[str, ...]] = (
            load_paraphrase_file(config.file) if config.file else {})
        self._cache: Dict[str, Tuple[str, ...]] = {}

    def __call__(self, instruction: str) -> Tuple[str, ...]:
        """Return the paraphrases of ``instruction`` (possibly none)."""
        key = _normalise(instruction).lower()
        if key not in self._cache:
            found: List[str] = list(self._table.get(key, ()))
            if self._config.command:
                found.extend(command_paraphrases(self._config.command, instruction,
                                                 self._config.command_count,
                                                 self._config.command_timeout_s))
            if self._config.templates:
                found.extend(template_paraphrases(instruction))
            unique = dict.fromkeys(item for item in found if item.lower() != key)
            self._cache[key] = tuple(unique)
        return self._cache[key]


def random_arm_target(rng: np.random.Generator, start: np.ndarray, max_offset_rad: float,
                      lower: np.ndarray, upper: np.ndarray,
                      margin_rad: float = 0.05) -> np.ndarray:
    """Draw [7] joint positions, rad: ``start`` plus a uniform offset per joint.

    Each offset is drawn from [-max_offset_rad, max_offset_rad]; the result is clipped to
    the joint limits ``lower`` / ``upper`` [7] less ``margin_rad``.
    """
    start = np.asarray(start, np.float64)
    if start.shape != (ARM_DOF,):
        raise ValueError(f'start must be [{ARM_DOF}] joint positions, got {start.shape}')
    if not max_offset_rad >= 0:
        raise ValueError(f'max_offset_rad must be >= 0, got {max_offset_rad!r}')
    offset = rng.uniform(-max_offset_rad, max_offset_rad, ARM_DOF)
    return np.clip(start + offset, np.asarray(lower) + margin_rad,
                   np.asarray(upper) - margin_rad)


@dataclass(frozen=True)
class Perturbation:
    """How one rollout differs from the plain task.

    Attributes:
        index: rollout number within its (task, seed).
        instruction: what the policy is told (the task's instruction or a paraphrase).
        paraphrased: ``instruction`` is a paraphrase.
        arm_target: [7] joint positions the arm moves to before the policy starts, rad, or
            None (the policy starts at the simulator's first frame).

    """

    index: int
    instruction: str
    paraphrased: bool
    arm_target: Optional[Tuple[float, ...]]

    def to_dict(self) -> dict:
        """Return a JSON-ready dict."""
        return {'index': self.index, 'instruction': self.instruction,
                'paraphrased': self.paraphrased,
                'arm_target': None if self.arm_target is None else list(self.arm_target)}


def plan_perturbations(seed: int, count: int, instruction: str,
                       paraphrases: Sequence[str], start_joints: np.ndarray,
                       lower: np.ndarray, upper: np.ndarray, paraphrase_fraction: float,
                       arm_fraction: float, max_offset_rad: float) -> List[Perturbation]:
    """Return ``count`` perturbations of one (task, seed), drawn from ``seed``.

    Rollout 0 is always the plain task (the policy's own behaviour). Each other rollout is
    paraphrased with probability ``paraphrase_fraction`` (when there are paraphrases; a
    uniform pick) and starts from a random arm state with probability ``arm_fraction``.
    """
    for name, value in (('paraphrase_fraction', paraphrase_fraction),
                        ('arm_fraction', arm_fraction)):
        check_range(name, value, 0.0, 1.0)
    rng = np.random.default_rng([int(seed), 0x1A7E])
    plans = [Perturbation(0, instruction, False, None)]
    for index in range(1, count):
        told, paraphrased = instruction, False
        if paraphrases and rng.random() < paraphrase_fraction:
            told, paraphrased = paraphrases[int(rng.integers(len(paraphrases)))], True
        target = None
        if rng.random() < arm_fraction:
            target = tuple(float(q) for q in random_arm_target(
                rng, start_joints, max_offset_rad, lower, upper))
        plans.append(Perturbation(index, told, paraphrased, target))
    return plans[:count]
