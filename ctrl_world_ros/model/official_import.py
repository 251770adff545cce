"""Import of the official Ctrl-World release (``checkpoint-10000.pt``) into our format.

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
import and reports every key; :func:`import_official_checkpoint` performs it.
"""

import collections
import dataclasses
import difflib
import hashlib
import json
from pathlib import Path
import pickle
import shutil
import types
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

from safetensors.torch import save_file
import torch
from torch import nn

from ctrl_world_ros.model.checkpoint import save_checkpoint
from ctrl_world_ros.model.config import get_config, TextConfig, WorldModelConfig
from ctrl_world_ros.model.world_model import CtrlWorldModel

#: Bumped whenever the mapping or the written metadata changes.
IMPORTER_VERSION = 1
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
DTYPES: Mapping[str, torch.dtype] = types.MappingProxyType({
    'bfloat16': torch.bfloat16, 'float16': torch.float16, 'float32': torch.float32})
#: Files up to this size get a full sha256; larger ones the sha256 of their first + last MiB.
FULL_HASH_LIMIT = 64 * 2 ** 20
_MIB = 2 ** 20
#: Tokenizer files of a local CLIP folder.
_TOKENIZER_FILES = ('tokenizer.json', 'tokenizer_config.json', 'vocab.json', 'merges.txt',
                    'special_tokens_map.json')

Shape = Tuple[int, ...]
PathLike = Union[str, Path]


# --------------------------------------------------------------------------- specs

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


def _without_text(config: WorldModelConfig) -> WorldModelConfig:
    return dataclasses.replace(config, text=TextConfig()) if config.text.enabled else config


def model_state_dict_spec(config: WorldModelConfig) -> Dict[str, Shape]:
    """Return the keys and shapes of ``CtrlWorldModel(config)`` (built on meta).

    The text embedder holds no weights (it reads its CLIP folder on first use), so the
    model is built with text off: the keys are the same and no folder is touched.
    """
    with torch.device('meta'):
        return _spec(CtrlWorldModel(_without_text(config)))


# ---------------------------------------------------------------------------- plan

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


# -------------------------------------------------------------------------- import

def load_official_state_dict(checkpoint_path: PathLike) -> Dict[str, torch.Tensor]:
    """Load an official ``.pt`` state dict without running any code from the file.

    ``torch.load(weights_only=True)`` memory-maps the tensors where the file format allows
    it; a file whose pickle needs anything beyond plain tensors and containers (custom
    classes, callables) is refused with ValueError, nothing of it executed.
    """
    path = Path(checkpoint_path)
    if not path.is_file():
        raise FileNotFoundError(f'official checkpoint not found: {path}')
    try:
        try:
            loaded = torch.load(str(path), map_location='cpu', weights_only=True, mmap=True)
        except RuntimeError as error:
            if 'mmap' not in str(error):
                raise
            # Legacy (non-zip) torch.save files cannot be memory-mapped.
            loaded = torch.load(str(path), map_location='cpu', weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(
            f'refusing to load {path}: torch.load(weights_only=True) cannot read it as a '
            f'plain state dict of tensors: its pickle asks to call functions or rebuild '
            f'custom classes (code execution), or it is not a torch checkpoint at all. '
            f'This importer never runs code from a file. Detail: {_reason(error)}') from None
    except (RuntimeError, EOFError, OSError) as error:
        raise ValueError(f'cannot read {path} as a torch checkpoint: {error}') from None
    if isinstance(loaded, Mapping) and not any(
            isinstance(value, torch.Tensor) for value in loaded.values()):
        for wrapper in ('state_dict', 'model'):
            if isinstance(loaded.get(wrapper), Mapping):
                loaded = loaded[wrapper]
                break
    if not isinstance(loaded, Mapping):
        raise ValueError(f'{path} holds a {type(loaded).__name__}, not a state dict')
    bad = [str(key) for key, value in loaded.items()
           if not isinstance(key, str) or not isinstance(value, torch.Tensor)]
    if bad:
        raise ValueError(f'{path}: {len(bad)} entries are not named tensors: {bad[:10]}')
    return dict(loaded)


def _reason(error: Exception) -> str:
    """Return the informative line of a weights-only unpickling error."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    useful = [line for line in lines if not line.startswith('Check the documentation')]
    return useful[-1] if useful else repr(error)


def file_fingerprint(path: PathLike) -> Dict[str, Any]:
    """Return name, size and a sha256 (full up to 64 MiB, else of the first + last MiB)."""
    path = Path(path)
    size = path.stat().st_size
    digest = hashlib.sha256()
    with open(path, 'rb') as handle:
        if size <= FULL_HASH_LIMIT:
            for block in iter(lambda: handle.read(_MIB), b''):
                digest.update(block)
            kind = 'sha256'
        else:
            digest.update(handle.read(_MIB))
            handle.seek(size - _MIB)
            digest.update(handle.read(_MIB))
            kind = 'sha256_first_last_mib'
    return {'file_name': path.name, 'size_bytes': size, kind: digest.hexdigest()}


def _parse_dtype(dtype: Union[str, torch.dtype]) -> torch.dtype:
    if isinstance(dtype, torch.dtype) and dtype in DTYPES.values():
        return dtype
    if isinstance(dtype, str) and dtype in DTYPES:
        return DTYPES[dtype]
    raise ValueError(f'dtype must be one of {", ".join(DTYPES)}, got {dtype!r}')


def _resolve_config(config: Union[str, WorldModelConfig]) -> WorldModelConfig:
    if isinstance(config, str):
        return get_config(config)
    if isinstance(config, WorldModelConfig):
        return config
    raise ValueError(f'config must be a config name or a WorldModelConfig, got {type(config)}')


def _json_file(path: Path) -> Dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f'missing {path}')
    return json.loads(path.read_text())


def check_svd_folder(svd_folder: PathLike, config: WorldModelConfig) -> Dict[str, Any]:
    """Check an SVD folder (diffusers layout) against ``config``; return what was compared.

    Reads ``unet/config.json`` and ``vae/config.json``; any field of our UNet / VAE config
    that disagrees raises ValueError (the official weights would not fit our model).
    """
    folder = Path(svd_folder)
    if not folder.is_dir():
        raise FileNotFoundError(f'SVD folder not found: {folder}')
    unet = _json_file(folder / 'unet' / 'config.json')
    vae = _json_file(folder / 'vae' / 'config.json')
    ours = {('unet', key): value for key, value in config.unet.to_dict().items()}
    vae_fields = ('latent_channels', 'block_out_channels', 'layers_per_block',
                  'scaling_factor', 'sample_size')
    ours.update({('vae', key): config.vae.to_dict()[key] for key in vae_fields})
    theirs = {'unet': unet, 'vae': vae}
    wrong, compared = [], []
    for (part, key), value in ours.items():
        if key not in theirs[part]:
            continue
        compared.append(f'{part}.{key}')
        found = theirs[part][key]
        if isinstance(found, int) and isinstance(value, (list, tuple)):
            found = [found] * len(value)
        if found != value:
            wrong.append(f'{part}.{key}: SVD folder {found!r}, config {config.name!r} '
                         f'{value!r}')
    if wrong:
        raise ValueError(f'{folder} does not match config {config.name!r}: ' + '; '.join(wrong))
    return {'folder': str(folder), 'fields_compared': len(compared)}


def _text_config(clip_folder: Optional[PathLike]):
    import transformers

    if clip_folder is None:
        return transformers.CLIPTextConfig()
    folder = Path(clip_folder)
    if not folder.is_dir():
        raise FileNotFoundError(f'CLIP folder not found: {folder}')
    _json_file(folder / 'config.json')
    return transformers.CLIPTextConfig.from_pretrained(str(folder), local_files_only=True)


def _write_text_encoder(folder: Path, tensors: Mapping[str, torch.Tensor], text_config,
                        clip_folder: Optional[PathLike]) -> bool:
    """Write a CLIPTextModelWithProjection folder; return True when a tokenizer was added."""
    import transformers

    folder.mkdir(parents=True, exist_ok=True)
    save_file({key: tensor.contiguous() for key, tensor in tensors.items()},
              str(folder / 'model.safetensors'), metadata={'format': 'pt'})
    text_config = transformers.CLIPTextConfig.from_dict(text_config.to_dict())
    text_config.architectures = ['CLIPTextModelWithProjection']
    text_config.save_pretrained(str(folder))
    if clip_folder is None:
        return False
    if not any((Path(clip_folder) / name).is_file() for name in _TOKENIZER_FILES):
        raise FileNotFoundError(f'no tokenizer files ({", ".join(_TOKENIZER_FILES)}) in '
                                f'the CLIP folder {clip_folder}')
    tokenizer = transformers.AutoTokenizer.from_pretrained(
        str(clip_folder), local_files_only=True, use_fast=False)
    tokenizer.save_pretrained(str(folder))
    return True


def _cast(tensor: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return tensor.to(dtype) if torch.is_floating_point(tensor) else tensor


def _prepare_out(out: Path) -> bool:
    """Refuse a non-empty output folder; return True when this call creates it."""
    if out.exists():
        if not out.is_dir():
            raise ValueError(f'output path {out} exists and is not a folder')
        if any(out.iterdir()):
            raise ValueError(f'output folder {out} is not empty; choose a new folder')
        return False
    return True


def import_official_checkpoint(checkpoint_path: PathLike, out_folder: PathLike,
                               svd_folder: Optional[PathLike] = None,
                               clip_folder: Optional[PathLike] = None,
                               dtype: Union[str, torch.dtype] = 'bfloat16',
                               config: Union[str, WorldModelConfig] = 'svd') -> Path:
    """Convert the official ``.pt`` into our checkpoint folder ``out_folder``; return it.

    Args:
        checkpoint_path: the official state dict (``checkpoint-10000.pt``), loaded with
            ``torch.load(weights_only=True, mmap=True)``: files needing code are refused.
        out_folder: a new or empty folder; our format (config.json, model.safetensors,
            metadata.json) plus ``text_encoder/`` when the checkpoint has a text encoder.
        svd_folder: optional SVD img2vid folder (diffusers layout), checked against the
            config (:func:`check_svd_folder`); its weights are not needed.
        clip_folder: optional CLIP ViT-B/32 folder: its text config and tokenizer complete
            ``text_encoder/`` and text conditioning is turned on. Without it the text
            weights are still written but text conditioning stays off.
        dtype: bfloat16, float16 or float32 for the floating tensors.
        config: our config (name or object) the weights are for; ``svd`` is the official.

    Raises ValueError listing the problems when the import plan is incomplete.
    """
    path = Path(checkpoint_path)
    out = Path(out_folder)
    target_dtype = _parse_dtype(dtype)
    base = _resolve_config(config)
    if not path.is_file():
        raise FileNotFoundError(f'official checkpoint not found: {path}')
    created = _prepare_out(out)
    svd_check = check_svd_folder(svd_folder, base) if svd_folder is not None else None
    text_config = _text_config(clip_folder)
    state = load_official_state_dict(path)
    plan = map_official_state_dict(state, base, text_encoder_spec(text_config))
    if not plan.complete:
        problems = plan.problems()
        raise ValueError(
            f'{path} does not fit config {base.name!r}: {len(problems)} problem(s):\n  '
            + '\n  '.join(problems[:40])
            + ('' if len(problems) <= 40 else f'\n  ... and {len(problems) - 40} more'))
    try:
        out.mkdir(parents=True, exist_ok=True)
        text_info: Dict[str, Any] = {'present': plan.has_text_encoder}
        final = base
        if plan.has_text_encoder:
            text_dir = (out / TEXT_ENCODER_FOLDER).resolve()
            tokenizer = _write_text_encoder(
                text_dir, {ours: _cast(state[key], target_dtype)
                           for key, ours in plan.text_encoder}, text_config, clip_folder)
            text_info.update(folder=TEXT_ENCODER_FOLDER, tokenizer=tokenizer,
                             projection_dim=int(text_config.projection_dim))
            if tokenizer:
                final = dataclasses.replace(base, text=TextConfig(
                    encoder_path=str(text_dir),
                    embedding_dim=int(text_config.projection_dim)))
            else:
                final = _without_text(base)
                text_info['note'] = ('no clip_folder given: the text encoder weights are in '
                                     'text_encoder/ without a tokenizer; text conditioning '
                                     'is off (re-import with a CLIP folder to turn it on)')
        text_info['enabled'] = final.text.enabled
        with torch.device('meta'):
            model = CtrlWorldModel(final)
        weights = {ours: _cast(state[key], target_dtype) for key, ours in plan.mapped}
        model.load_state_dict(weights, strict=True, assign=True)
        model.eval()
        metadata = {
            'importer': __name__,
            'importer_version': IMPORTER_VERSION,
            'source': file_fingerprint(path),
            'dtype': str(target_dtype).replace('torch.', ''),
            'coverage': plan.summary(),
            'text_encoder': text_info,
            'svd_folder_check': svd_check,
        }
        return save_checkpoint(model, out, metadata=metadata)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for child in out.iterdir():
                if child.is_dir():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink()
        raise
