"""Named training recipes: everything needed to reproduce a shipped model from seeds.

``default`` is the recipe of the model shipped in the package: the compositing world
model (``model.composite``) trained from scratch on two synthetic simulator datasets
(``ctrl-world sim generate`` with the recipe's dataset settings: the base tasks, and the
downstream tasks of the improvement experiment), frame cache first, then the network.
``composite_tiny`` runs that pipeline in seconds (tests). The
``ablation_no_memory_candidate``, ``ablation_no_carried`` and ``ablation_no_arm_masks``
recipes train the default without one of its parts, with the same data and budget.

``latent_default`` is the recipe of the earlier latent model (shipped as
``latent_default``): its config trained from scratch on the synthetic simulator dataset,
VAE first, then the diffusion model on cached latents, 6000 steps in two 3000-step
cosine cycles. ``svd_finetune`` fine-tunes the official-size model (imported with
``ctrl-world model import-official``) with the reference's optimiser settings. ``tiny``
exercises every latent stage in seconds. The latent ``ablation_*`` recipes train the
paper's ablations of ``latent_default`` with its data, budget and VAE (``--vae-from``):
no memory (the current frame only), one pose token per chunk, a single view.
``latent_default_detail_vae`` is ``latent_default`` with a detail-weighted autoencoder
loss (``VAETrainConfig.detail_weight``), so the simulator's small blocks survive it.
"""

from dataclasses import dataclass, field
import difflib
from types import MappingProxyType
from typing import Callable, Mapping, Optional, Tuple, Union

from ctrl_world_ros.sim.dataset import DatasetConfig
from ctrl_world_ros.sim.tasks import DOWNSTREAM_TASK_NAMES
from ctrl_world_ros.training.composite_trainer import CompositeTrainConfig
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


@dataclass(frozen=True)
class CompositeRecipe:
    """A reproducible training run of a compositing world model.

    Attributes:
        name: recipe name.
        model_config: composite config name (``ctrl_world_ros.model.composite.config``).
        datasets: the synthetic datasets it trains on, in ``--data`` order (empty: the
            user's data).
        train: the training settings.

    """

    name: str
    model_config: str
    datasets: Tuple[DatasetConfig, ...]
    train: CompositeTrainConfig = field(default_factory=CompositeTrainConfig)


AnyRecipe = Union[Recipe, CompositeRecipe]

COMPOSITE_DATASETS = (
    DatasetConfig(episodes=800, seed=0),
    DatasetConfig(episodes=200, seed=21, tasks=DOWNSTREAM_TASK_NAMES))
"""The default's data: ``sim generate --episodes 800 --seed 0`` (base tasks) and
``--episodes 200 --seed 21 --tasks`` the downstream tasks."""


def _composite(name: str = 'default',
               model_config: str = 'default') -> Callable[[], CompositeRecipe]:
    def build() -> CompositeRecipe:
        return CompositeRecipe(name=name, model_config=model_config,
                               datasets=COMPOSITE_DATASETS,
                               train=CompositeTrainConfig(steps=2000))
    return build


def _composite_tiny() -> CompositeRecipe:
    return CompositeRecipe(
        name='composite_tiny', model_config='composite_tiny',
        datasets=(DatasetConfig(episodes=4, seed=0, image_height=32, image_width=64),),
        train=CompositeTrainConfig(steps=6, batch_size=2, warmup_steps=2, checkpoint_every=3,
                                   validate_every=3, validation_batches=1, log_every=1))


def _default_train(**changes) -> TrainConfig:
    settings = {'steps': 6000, 'cycle_steps': 3000, 'batch_size': 8, 'learning_rate': 3e-4,
                'warmup_steps': 100, 'ema_decay': 0.995, 'checkpoint_every': 250,
                'validate_every': 1000}
    return TrainConfig(**{**settings, **changes})


def _default(name: str = 'latent_default', **vae_changes) -> Recipe:
    return Recipe(
        name=name, model_config='latent_default',
        dataset=DatasetConfig(episodes=1200, seed=0),
        vae=VAETrainConfig(**{'steps': 1500, 'batch_size': 32, 'learning_rate': 1e-3,
                              **vae_changes}),
        train=_default_train())


def _default_detail_vae() -> Recipe:
    return _default('latent_default_detail_vae', detail_weight=4.0)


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


RECIPES: Mapping[str, Callable[[], AnyRecipe]] = MappingProxyType({
    'default': _composite(),
    'composite_tiny': _composite_tiny,
    'ablation_no_memory_candidate': _composite('ablation_no_memory_candidate',
                                               'default_no_memory_candidate'),
    'ablation_no_carried': _composite('ablation_no_carried', 'default_no_carried'),
    'ablation_no_arm_masks': _composite('ablation_no_arm_masks', 'default_no_arm_masks'),
    'ablation_no_arm_warp': _composite('ablation_no_arm_warp', 'default_no_arm_warp'),
    'ablation_no_inpainting': _composite('ablation_no_inpainting', 'default_no_inpainting'),
    'latent_default': _default,
    'latent_default_detail_vae': _default_detail_vae,
    'svd_finetune': _svd_finetune,
    'tiny': _tiny,
    'ablation_no_memory': _ablation('ablation_no_memory', 'latent_default_no_memory',
                                    history_indices=(-1,)),
    'ablation_chunk_token': _ablation('ablation_chunk_token',
                                      'latent_default_chunk_token'),
    'ablation_single_view': _ablation('ablation_single_view',
                                      'latent_default_single_view'),
})


def get_recipe(name: str) -> AnyRecipe:
    """Return the named recipe; unknown names suggest the closest."""
    if name in RECIPES:
        return RECIPES[name]()
    close = difflib.get_close_matches(str(name), list(RECIPES), n=1)
    hint = f'; did you mean {close[0]!r}?' if close else ''
    raise ValueError(f'unknown recipe {name!r} (known: {", ".join(RECIPES)}){hint}')
