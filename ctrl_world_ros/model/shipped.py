"""Models shipped inside the package (checkpoint folders under ``model/assets``).

``default`` is the small world model trained by ``ctrl-world train --recipe default`` on
the synthetic simulator dataset; its model card is ``assets/default/MODEL_CARD.md``.
``assets/sim_start.mcap`` is a simulator start frame (3 views at 192x320 and the DROID
reset joints of a pick-and-place episode: ``ctrl-world sim generate --episodes 1 --seed 7
--max-steps 2 --hold-steps 2 --height 192 --width 320 --tasks pick_place --mix 1 0 0 0 0
--validation-fraction 0``), where the nodes start when no initial observation is given.
"""

from pathlib import Path
from typing import Optional

from ctrl_world_ros.model.checkpoint import CONFIG_FILE

SHIPPED_DIR = Path(__file__).resolve().parent / 'assets'
MODEL_CARD = 'MODEL_CARD.md'
SIM_START = SHIPPED_DIR / 'sim_start.mcap'
"""The shipped simulator start frame (an MCAP episode of 3 control steps)."""


def shipped_checkpoint(name: str) -> Optional[Path]:
    """Return the shipped checkpoint folder of config ``name``, or None if none is shipped."""
    folder = SHIPPED_DIR / str(name)
    return folder if (folder / CONFIG_FILE).is_file() else None
