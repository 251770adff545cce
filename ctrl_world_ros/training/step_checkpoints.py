"""A training run's step checkpoints (``checkpoints/step_NNNNNNN``), written atomically.

The world-model trainers (``trainer.py``, latent; ``composite_trainer.py``, compositing)
keep the same layout: each step folder holds the model as the trainer saves it for use
(its EMA, in the model's own checkpoint format) and the training state to resume from (the
step, the optimiser state and the raw trained weights, one ``torch.save`` file). The folder
is written as ``step_NNNNNNN.partial`` and renamed when complete, so a killed run leaves no
half-written checkpoint under the final name.
"""

from pathlib import Path
import shutil
from typing import Callable

import torch


def write_step_checkpoint(out: Path, step: int, model: torch.nn.Module,
                          optimizer: torch.optim.Optimizer, state_file: str,
                          save_model: Callable[[Path], object]) -> Path:
    """Write ``out/checkpoints/step_NNNNNNN``; return it.

    ``save_model(folder)`` writes the model for use into the folder; the training state
    (step, optimiser state, ``model``'s raw parameters) goes to ``state_file`` beside it.
    """
    folder = out / 'checkpoints' / f'step_{step:07d}'
    partial = folder.with_name(folder.name + '.partial')
    if partial.exists():
        shutil.rmtree(partial)
    save_model(partial)
    raw = {name: p.detach().cpu().contiguous() for name, p in model.named_parameters()}
    torch.save({'step': step, 'optimizer': optimizer.state_dict(), 'weights': raw},
               partial / state_file)
    if folder.exists():
        shutil.rmtree(folder)
    partial.rename(folder)
    return folder


def restore_training_state(state_path: Path, model: torch.nn.Module,
                           optimizer: torch.optim.Optimizer) -> int:
    """Load a step checkpoint's training state into ``model`` and ``optimizer``; return its step.

    The raw parameters are copied into ``model`` (nothing unpickled but tensors); the
    model for use (an EMA) is the caller's to load from the folder.
    """
    state = torch.load(state_path, map_location='cpu', weights_only=True)
    with torch.no_grad():
        named = dict(model.named_parameters())
        for name, tensor in state['weights'].items():
            named[name].copy_(tensor)
    optimizer.load_state_dict(state['optimizer'])
    return int(state['step'])
