"""The control steps an episode may still take: a robot node's ``max_episode_steps`` (no rclpy).

:class:`EpisodeBudget` counts the command steps handed on for prediction in the open
episode. A chunk that would pass the limit is cut to the steps left (the rest, and what
is still buffered, dropped); once the limit is reached the episode is ``full`` and further
commands are refused until the next episode starts. Each call says what to log.
"""

from typing import Callable, List, Optional, Tuple

from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.rollout.command_buffer import CommandChunk


class EpisodeBudget:
    """The step budget of one episode after another (``limit`` steps each; 0 = no limit)."""

    def __init__(self, limit: int):
        """Start with an empty first episode."""
        check_int('max_episode_steps', limit, 0, 'an integer')
        self.limit = limit
        self.planned = 0
        self.full = False

    def start_episode(self) -> None:
        """Forget the steps of the previous episode."""
        self.planned = 0
        self.full = False

    def take(self, chunk: CommandChunk, discard_buffered: Callable[[], int]
             ) -> Tuple[Optional[CommandChunk], List[str]]:
        """Return ``chunk`` cut to the steps left (None: none left) and the warnings to log.

        ``discard_buffered`` drops the commands still buffered and returns their step
        count; it is called when the chunk passes the limit. A warning reads 'reached
        max_episode_steps=N: ...' (the caller names the episode before it).
        """
        if not self.limit:
            self.planned += chunk.num_steps
            return chunk, []
        warnings = []
        left = self.limit - self.planned
        if chunk.num_steps > left:
            dropped = chunk.num_steps - max(left, 0) + discard_buffered()
            warnings.append(f'reached max_episode_steps={self.limit}: {dropped} command steps '
                            'dropped; further commands are refused until ~/reset')
            self.full = True
            if left <= 0:
                return None, warnings
            chunk = CommandChunk(chunk.velocities[:left], chunk.gripper[:left], chunk.reason)
        self.planned += chunk.num_steps
        if self.planned >= self.limit and not self.full:
            self.full = True
            warnings.append(f'reached max_episode_steps={self.limit}: further commands are '
                            'refused until ~/reset')
        return chunk, warnings
