"""Named training recipes: everything needed to reproduce a shipped model from seeds.

``default`` is the recipe of the model shipped in the package: the ``default`` config
trained from scratch on the synthetic simulator dataset (``ctrl-world sim generate``
with the recipe's dataset settings), VAE first, then the diffusion model on cached
latents: 6000 steps in two 3000-step cosine cycles (the first cycle alone was the model
shipped before; a finished 3000-step run resumes into the second). ``svd_finetune``
fine-tunes the official-size model (imported with ``ctrl-world model import-official``)
with the reference's optimiser settings. ``tiny`` exercises every stage in seconds
(tests, smoke runs). The ``ablation_*`` recipes train the paper's ablations of
``default`` with its data and budget and its VAE (``--vae-from``): no memory (the
current frame only), one pose token per chunk, a single view. ``default_detail_vae`` is
``default`` with a detail-weighted autoencoder loss (``VAETrainConfig.detail_weight``), so
that the simulator's 2-3-pixel blocks survive the autoencoder.
"""

from dataclasses import dataclass, field
import difflib
from types import MappingProxyType
from typing import Callable, Mapping, Optional

from ctrl_world_ros.sim.dataset import DatasetConfig
from ctrl_world_ros.training.trainer import TrainConfig
from ctrl_world_ros.training.vae import VAETrainConfig


@dataclass(frozen=True)
class Recipe:
    """A reproducible training run.

    Attributes:
        name: recipe name.
        model_config: world-model config name (``ctrl_world_ros.model.config``).
        dataset: the synthetic dataset it trains on (None: the user's data).
        vae: autoencoder training (None: keep the model's VAE, e.g. the SVD one).
        train: diffusion training.

    """

    name: str
    model_config: str
    dataset: Optional[DatasetConfig]
    vae: Optional[VAETrainConfig]
    train: TrainConfig = field(default_factory=TrainConfig)


def _default_train(**changes) -> TrainConfig:
    settings = {'steps': 6000, 'cycle_steps': 3000, 'batch_size': 8, 'learning_rate': 3e-4,
                'warmup_steps': 100, 'ema_decay': 0.995, 'checkpoint_every': 250,
                'validate_every': 1000}
    return TrainConfig(**{**settings, **changes})


def _default(name: str = 'default', **vae_changes) -> Recipe:
    return Recipe(
        name=name, model_config='default',
        dataset=DatasetConfig(episodes=1200, seed=0),
        vae=VAETrainConfig(**{'steps': 1500, 'batch_size': 32, 'learning_rate': 1e-3,
                              **vae_changes}),
        train=_default_train())


def _default_detail_vae() -> Recipe:
    return _default('default_detail_vae', detail_weight=4.0)


def _ablation(name: str, model_config: str, **train_changes) -> Callable[[], Recipe]:
    """Return an ablation of ``default``: same data and budget, its VAE (--vae-from)."""
    def build() -> Recipe:
        return Recipe(name=name, model_config=model_config,
                      dataset=DatasetConfig(episodes=1200, seed=0), vae=None,
                      train=_default_train(**train_changes))
    return build


def _svd_finetune() -> Recipe:
    return Recipe(
        name='svd_finetune', model_config='svd', dataset=None, vae=None,
        train=TrainConfig(steps=20000, batch_size=4, learning_rate=1e-5, warmup_steps=500,
                          weight_decay=0.01, ema_decay=0.0, mixed_precision='fp16',
                          checkpoint_every=1000, validate_every=2000))


def _tiny() -> Recipe:
    return Recipe(
        name='tiny', model_config='tiny', dataset=DatasetConfig(episodes=4, seed=0),
        vae=VAETrainConfig(steps=20, batch_size=8, scale_samples=64),
        train=TrainConfig(steps=20, batch_size=2, warmup_steps=5, checkpoint_every=10,
                          validate_every=10, log_every=5, history_indices=(0, -1)))


RECIPES: Mapping[str, Callable[[], Recipe]] = MappingProxyType({
    'default': _default,
    'default_detail_vae': _default_detail_vae,
    'svd_finetune': _svd_finetune,
    'tiny': _tiny,
    'ablation_no_memory': _ablation('ablation_no_memory', 'default_no_memory',
                                    history_indices=(-1,)),
    'ablation_chunk_token': _ablation('ablation_chunk_token', 'default_chunk_token'),
    'ablation_single_view': _ablation('ablation_single_view', 'default_single_view'),
})


def get_recipe(name: str) -> Recipe:
    """Return the named recipe; unknown names suggest the closest."""
    if name in RECIPES:
        return RECIPES[name]()
    close = difflib.get_close_matches(str(name), list(RECIPES), n=1)
    hint = f'; did you mean {close[0]!r}?' if close else ''
    raise ValueError(f'unknown recipe {name!r} (known: {", ".join(RECIPES)}){hint}')
