"""Import of the official Ctrl-World release (``checkpoint-10000.pt``) into our format.

:func:`import_official_checkpoint` reads the official state dict without running code from
the file (:func:`load_official_state_dict`), plans where every key goes
(:mod:`ctrl_world_ros.model.official_key_map`, which also describes the official
components), optionally checks an SVD folder against our config (:func:`check_svd_folder`),
writes the CLIP text encoder as a folder of its own and our checkpoint folder with the
import's facts (source fingerprint, dtype, coverage) in its metadata.
"""

import dataclasses
import hashlib
import json
from pathlib import Path
import pickle
import shutil
import types
from typing import Any, Dict, Mapping, Optional, Union

from safetensors.torch import save_file
import torch

from ctrl_world_ros.model.checkpoint import save_checkpoint
from ctrl_world_ros.model.config import get_config, TextConfig, WorldModelConfig
from ctrl_world_ros.model.official_key_map import (
    map_official_state_dict, TEXT_ENCODER_FOLDER, text_encoder_spec, without_text)
from ctrl_world_ros.model.world_model import CtrlWorldModel

#: Bumped whenever the mapping (``official_key_map``) or the written metadata changes.
IMPORTER_VERSION = 1
DTYPES: Mapping[str, torch.dtype] = types.MappingProxyType({
    'bfloat16': torch.bfloat16, 'float16': torch.float16, 'float32': torch.float32})
#: Files up to this size get a full sha256; larger ones the sha256 of their first + last MiB.
FULL_HASH_LIMIT = 64 * 2 ** 20
_MIB = 2 ** 20
#: Tokenizer files of a local CLIP folder.
_TOKENIZER_FILES = ('tokenizer.json', 'tokenizer_config.json', 'vocab.json', 'merges.txt',
                    'special_tokens_map.json')

PathLike = Union[str, Path]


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
                final = without_text(base)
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
