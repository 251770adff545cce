"""The official Ctrl-World checkpoint's keys and where each goes in our model (no file read).

The official checkpoint is the ``state_dict()`` of the reference's whole world-model
module, saved with ``torch.save`` after ``accelerate``'s ``unwrap_model`` (a wrapped save
would prefix every key with ``module.``; both are accepted). Its top-level components:

* ``unet.``: SVD img2vid's spatio-temporal UNet (parameter names of diffusers'
  ``UNetSpatioTemporalConditionModel``) -> our ``unet.``;
* ``vae.``: SVD's ``AutoencoderKLTemporalDecoder`` -> our ``vae.``;
* ``action_encoder.action_encode.{0,2,4}``: the pose MLP -> the same names here;
* ``text_encoder.``: the CLIP ViT-B/32 ``CLIPTextModelWithProjection``. Our model keeps
  no text weights (:class:`~ctrl_world_ros.model.pose_encoder.ClipTextEmbedder` reads a
  local CLIP folder lazily), so these tensors are written as such a folder,
  ``<out>/text_encoder`` (weights + config, plus the tokenizer of ``clip_folder``), which
  ``config.text.encoder_path`` then points at;
* ``image_encoder.``: SVD's CLIP ViT-H/14 image encoder, which Ctrl-World never calls
  (the pose tokens replace SVD's image embedding): ignored, with that reason.

:func:`official_state_dict_spec` lists the official keys and shapes from public facts
(modules built on the meta device, no memory); :func:`map_official_state_dict` plans the
import and reports every key (:class:`ImportPlan`, :func:`coverage_report`);
:func:`ctrl_world_ros.model.official_import.import_official_checkpoint` performs it.
"""

import collections
import dataclasses
import difflib
import types
from typing import Any, Dict, List, Mapping, Optional, Tuple

import torch
from torch import nn

from ctrl_world_ros.model.config import get_config, TextConfig, WorldModelConfig
from ctrl_world_ros.model.world_model import CtrlWorldModel

#: The official module's submodules in registration (state-dict) order.
OFFICIAL_COMPONENTS = ('unet', 'vae', 'image_encoder', 'text_encoder', 'action_encoder')
#: Components whose keys keep their names in our model.
MODEL_COMPONENTS = ('unet', 'vae', 'action_encoder')
#: Prefix a distributed / accelerate wrapper adds to every key.
WRAPPER_PREFIX = 'module.'
#: Sub-folder of an imported checkpoint holding the official CLIP text encoder.
TEXT_ENCODER_FOLDER = 'text_encoder'
#: The official pose MLP: 7 -> 1024 -> 1024 -> 1024.
OFFICIAL_POSE_DIM = 7
OFFICIAL_POSE_WIDTH = 1024
#: SVD img2vid's ``image_encoder/config.json``: OpenCLIP ViT-H/14 (CLIPVisionConfig kwargs).
SVD_IMAGE_ENCODER_CONFIG: Mapping[str, Any] = types.MappingProxyType({
    'hidden_size': 1280,
    'intermediate_size': 5120,
    'num_hidden_layers': 32,
    'num_attention_heads': 16,
    'patch_size': 14,
    'image_size': 224,
    'num_channels': 3,
    'projection_dim': 1024,
    'hidden_act': 'gelu',
    'layer_norm_eps': 1e-5,
})
IMAGE_ENCODER_REASON = (
    'unused by Ctrl-World (SVD image conditioning is replaced by pose tokens): the reference '
    'keeps the frozen SVD CLIP image encoder as a submodule, but neither its training '
    'forward nor its rollout pipeline calls it')
POSITION_IDS_REASON = (
    'non-persistent position-id buffer of a transformers CLIP model (rebuilt on load)')

Shape = Tuple[int, ...]


def _spec(module: torch.nn.Module, prefix: str = '') -> Dict[str, Shape]:
    return {prefix + name: tuple(tensor.shape) for name, tensor in module.state_dict().items()}


def text_encoder_spec(text_config: Any = None) -> Dict[str, Shape]:
    """Return the state-dict keys and shapes of a ``CLIPTextModelWithProjection`` (meta).

    ``text_config`` is a ``transformers.CLIPTextConfig``; None means its defaults, which
    are CLIP ViT-B/32's text tower (width 512, 12 layers, projection 512).
    """
    import transformers

    config = transformers.CLIPTextConfig() if text_config is None else text_config
    with torch.device('meta'):
        return _spec(transformers.CLIPTextModelWithProjection(config))


def official_state_dict_spec(text: bool = True) -> Dict[str, Shape]:
    """Return the keys and shapes of the official ``checkpoint-10000.pt`` (no memory used).

    The reference module is rebuilt from public facts on the meta device: diffusers'
    default ``UNetSpatioTemporalConditionModel``, SVD's temporal-decoder VAE (the settings
    of ``get_config('svd').vae``), SVD's CLIP ViT-H/14 image encoder, CLIP ViT-B/32's
    text encoder (left out when ``text`` is False) and the 7 -> 1024 -> 1024 -> 1024 pose
    MLP, in the reference's registration order.
    """
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel
    import transformers

    svd = get_config('svd')
    spec: Dict[str, Shape] = {}
    with torch.device('meta'):
        spec.update(_spec(UNetSpatioTemporalConditionModel(), 'unet.'))
        vae = svd.vae
        spec.update(_spec(AutoencoderKLTemporalDecoder(
            in_channels=3, out_channels=3,
            down_block_types=('DownEncoderBlock2D',) * len(vae.block_out_channels),
            block_out_channels=vae.block_out_channels, layers_per_block=vae.layers_per_block,
            latent_channels=vae.latent_channels, sample_size=vae.sample_size,
            scaling_factor=vae.scaling_factor), 'vae.'))
        vision = transformers.CLIPVisionConfig(**SVD_IMAGE_ENCODER_CONFIG)
        spec.update(_spec(transformers.CLIPVisionModelWithProjection(vision), 'image_encoder.'))
    if text:
        spec.update({'text_encoder.' + key: shape
                     for key, shape in text_encoder_spec().items()})
    width = OFFICIAL_POSE_WIDTH
    with torch.device('meta'):
        mlp = nn.ModuleDict({'action_encode': nn.Sequential(
            nn.Linear(OFFICIAL_POSE_DIM, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
            nn.Linear(width, width))})
        spec.update(_spec(mlp, 'action_encoder.'))
    return spec


def without_text(config: WorldModelConfig) -> WorldModelConfig:
    """Return ``config`` with text conditioning off (its model has the same keys)."""
    return dataclasses.replace(config, text=TextConfig()) if config.text.enabled else config


def model_state_dict_spec(config: WorldModelConfig) -> Dict[str, Shape]:
    """Return the keys and shapes of ``CtrlWorldModel(config)`` (built on meta).

    The text embedder holds no weights (it reads its CLIP folder on first use), so the
    model is built with text off: the keys are the same and no folder is touched.
    """
    with torch.device('meta'):
        return _spec(CtrlWorldModel(without_text(config)))


@dataclasses.dataclass(frozen=True)
class ShapeMismatch:
    """An official tensor whose destination has another shape."""

    official_key: str
    target_key: str
    destination: str
    official_shape: Shape
    target_shape: Shape

    def describe(self) -> str:
        """Return a one-line description."""
        return (f'{self.official_key} {list(self.official_shape)} -> {self.destination} '
                f'{self.target_key} {list(self.target_shape)}')


@dataclasses.dataclass(frozen=True)
class ImportPlan:
    """Where every official key goes, and what is wrong.

    Official keys are as given (with any wrapper prefix); ``prefix`` is the prefix
    stripped before matching. ``mapped`` pairs official keys with our model's keys,
    ``text_encoder`` with the keys of the written CLIP text folder; ``ignored`` pairs keys
    with the reason; ``unmatched`` pairs keys that have no destination with why. ``missing``
    lists our model's keys nothing fills, ``text_missing`` the CLIP text keys nothing fills
    (only checked when the checkpoint has a text encoder).
    """

    config_name: str
    prefix: str
    official_count: int
    model_count: int
    mapped: Tuple[Tuple[str, str], ...]
    text_encoder: Tuple[Tuple[str, str], ...]
    ignored: Tuple[Tuple[str, str], ...]
    unmatched: Tuple[Tuple[str, str], ...]
    missing: Tuple[str, ...]
    text_missing: Tuple[str, ...]
    mismatches: Tuple[ShapeMismatch, ...]

    @property
    def complete(self) -> bool:
        """Return True when every key is accounted for and every model key is filled."""
        return not (self.unmatched or self.missing or self.text_missing or self.mismatches)

    @property
    def has_text_encoder(self) -> bool:
        """Return True when the checkpoint carries a text encoder."""
        return bool(self.text_encoder)

    def ignored_by_reason(self) -> Dict[str, int]:
        """Return how many keys each ignore reason covers."""
        return dict(collections.Counter(reason for _, reason in self.ignored))

    def problems(self) -> List[str]:
        """Return one human-readable line per problem (empty when complete)."""
        lines = []
        missing = list(self.missing)
        for key, why in self.unmatched:
            close = difflib.get_close_matches(_strip(key, self.prefix), missing, n=1,
                                              cutoff=0.8)
            hint = f' (did you mean {close[0]!r}?)' if close else ''
            lines.append(f'unmatched official key {key!r}: {why}{hint}')
        lines += [f'shape mismatch: {item.describe()}' for item in self.mismatches]
        lines += [f'model key {key!r} is not filled by the checkpoint' for key in self.missing]
        lines += [f'text encoder key {key!r} is not filled by the checkpoint'
                  for key in self.text_missing]
        return lines

    def summary(self) -> Dict[str, Any]:
        """Return the coverage report as a JSON-ready dict of counts."""
        accounted = len(self.mapped) + len(self.text_encoder) + len(self.ignored)
        filled = self.model_count - len(self.missing)
        components = collections.Counter(
            _strip(key, self.prefix).split('.', 1)[0]
            for key, _ in self.mapped + self.text_encoder + self.ignored + self.unmatched)
        return {
            'config': self.config_name,
            'official_keys': self.official_count,
            'official_keys_by_component': dict(sorted(components.items())),
            'prefix_stripped': self.prefix,
            'mapped_to_model': len(self.mapped),
            'written_to_text_encoder_folder': len(self.text_encoder),
            'ignored': len(self.ignored),
            'ignored_by_reason': self.ignored_by_reason(),
            'unmatched': len(self.unmatched),
            'official_accounted_fraction': (accounted / self.official_count
                                            if self.official_count else 1.0),
            'model_keys': self.model_count,
            'model_keys_filled': filled,
            'model_keys_missing': len(self.missing),
            'model_filled_fraction': filled / self.model_count if self.model_count else 1.0,
            'text_encoder_keys_missing': len(self.text_missing),
            'shape_mismatches': len(self.mismatches),
            'complete': self.complete,
        }


def _strip(key: str, prefix: str) -> str:
    return key[len(prefix):] if prefix and key.startswith(prefix) else key


def _shape(key: str, value: Any) -> Shape:
    if isinstance(value, torch.Tensor):
        return tuple(value.shape)
    if isinstance(value, (tuple, list, torch.Size)) and all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value):
        return tuple(value)
    raise ValueError(f'official entry {key!r} must be a tensor or a shape, got {type(value)}')


def wrapper_prefix(keys) -> str:
    """Return the ``module.`` prefix(es) shared by every key ('' when there is none)."""
    keys = list(keys)
    prefix = ''
    while keys and all(key.startswith(prefix + WRAPPER_PREFIX) for key in keys):
        prefix += WRAPPER_PREFIX
    return prefix


def map_official_state_dict(official: Mapping[str, Any],
                            config: Optional[WorldModelConfig] = None,
                            text_spec: Optional[Mapping[str, Shape]] = None) -> ImportPlan:
    """Plan the import of an official state dict (tensors or shapes) onto our model.

    ``config`` is our model's config (default: ``get_config('svd')``); ``text_spec`` the
    keys and shapes of the CLIP text model the ``text_encoder.`` tensors are written as
    (default: :func:`text_encoder_spec`, CLIP ViT-B/32). Nothing is loaded or copied.
    """
    if not isinstance(official, Mapping):
        raise ValueError(f'official state dict must be a mapping, got {type(official)}')
    config = get_config('svd') if config is None else config
    if not isinstance(config, WorldModelConfig):
        raise ValueError(f'config must be a WorldModelConfig, got {type(config)}')
    prefix = wrapper_prefix(official)
    ours = model_state_dict_spec(config)
    mapped, text_pairs, ignored, unmatched, mismatches = [], [], [], [], []
    filled, text_filled = set(), set()
    text_keys: Optional[Mapping[str, Shape]] = None
    for key, value in official.items():
        if not isinstance(key, str):
            raise ValueError(f'official state dict keys must be strings, got {key!r}')
        shape = _shape(key, value)
        name = _strip(key, prefix)
        component, _, rest = name.partition('.')
        if component in MODEL_COMPONENTS:
            if name not in ours:
                unmatched.append((key, f'no tensor of that name in CtrlWorldModel '
                                       f'({config.name})'))
            elif name in filled:
                unmatched.append((key, f'{name!r} is already filled by another key'))
            else:
                filled.add(name)
                mapped.append((key, name))
                if ours[name] != shape:
                    mismatches.append(ShapeMismatch(key, name, 'model', shape, ours[name]))
        elif component == 'text_encoder':
            if text_keys is None:
                text_keys = text_encoder_spec() if text_spec is None else text_spec
            if rest in text_keys:
                text_filled.add(rest)
                text_pairs.append((key, rest))
                if text_keys[rest] != shape:
                    mismatches.append(ShapeMismatch(key, rest, TEXT_ENCODER_FOLDER, shape,
                                                    text_keys[rest]))
            elif rest.endswith('position_ids'):
                ignored.append((key, POSITION_IDS_REASON))
            else:
                unmatched.append((key, 'no tensor of that name in the CLIP text model '
                                       '(CLIPTextModelWithProjection)'))
        elif component == 'image_encoder':
            ignored.append((key, IMAGE_ENCODER_REASON))
        else:
            unmatched.append((key, f'unknown component {component!r} (the official module '
                                   f'has {", ".join(OFFICIAL_COMPONENTS)})'))
    text_missing = () if text_keys is None else tuple(
        key for key in text_keys if key not in text_filled)
    return ImportPlan(
        config_name=config.name, prefix=prefix, official_count=len(official),
        model_count=len(ours), mapped=tuple(mapped), text_encoder=tuple(text_pairs),
        ignored=tuple(ignored), unmatched=tuple(unmatched),
        missing=tuple(key for key in ours if key not in filled), text_missing=text_missing,
        mismatches=tuple(mismatches))


def coverage_report(text: bool = True) -> Dict[str, Any]:
    """Return the coverage summary of the official spec onto ``get_config('svd')`` (meta)."""
    spec = official_state_dict_spec(text=text)
    report = map_official_state_dict(spec).summary()
    per_component = collections.Counter()
    for key, shape in spec.items():
        per_component[key.split('.', 1)[0]] += int(torch.Size(shape).numel())
    report['official_parameters_by_component'] = dict(per_component)
    report['official_parameters'] = sum(per_component.values())
    return report
