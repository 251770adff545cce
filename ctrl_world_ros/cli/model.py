"""The ``ctrl-world model`` command group: official import, key coverage, model info.

* ``model import-official --checkpoint PT --out DIR``: convert the official Ctrl-World
  ``checkpoint-10000.pt`` into our checkpoint folder;
* ``model key-coverage``: map the official state dict (rebuilt on the meta device from
  public facts) onto our ``svd`` model and print the coverage report as JSON;
* ``model info DIR|CONFIG_NAME``: config summary and parameter counts per component.

Runnable on its own as ``python -m ctrl_world_ros.cli.model model ...``.
"""

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, Dict

from ctrl_world_ros.model.config import config_names, get_config, TextConfig, WorldModelConfig


def _print_json(data: Dict[str, Any]) -> None:
    print(json.dumps(data, indent=2, sort_keys=False))


def _import_official(args: argparse.Namespace) -> int:
    from ctrl_world_ros.model.checkpoint import read_metadata
    from ctrl_world_ros.model.official_import import import_official_checkpoint

    folder = import_official_checkpoint(
        args.checkpoint, args.out, svd_folder=args.svd_folder, clip_folder=args.clip_folder,
        dtype=args.dtype, config=args.config)
    user = read_metadata(folder)['user']
    _print_json({'out': str(folder), 'dtype': user['dtype'], 'source': user['source'],
                 'coverage': user['coverage'], 'text_encoder': user['text_encoder']})
    return 0


def _key_coverage(args: argparse.Namespace) -> int:
    from ctrl_world_ros.model.official_key_map import coverage_report

    report = coverage_report(text=not args.no_text)
    _print_json(report)
    return 0 if report['complete'] else 1


def _config_summary(config: WorldModelConfig) -> Dict[str, Any]:
    return {
        'name': config.name,
        'views': config.num_views,
        'view_size_hw': [config.view_height, config.view_width],
        'latent_chw_stacked': [config.latent_channels, config.stacked_latent_height,
                               config.latent_width],
        'num_history': config.num_history,
        'num_future': config.num_future,
        'future_includes_current': config.future_includes_current,
        'pose_dim': config.pose_dim,
        'pose_hidden': config.pose_hidden,
        'frame_token_dim': config.frame_token_dim,
        'unet_block_out_channels': list(config.unet.block_out_channels),
        'vae_kind': config.vae.kind,
        'text': config.text.to_dict(),
    }


def _parameter_counts(config: WorldModelConfig) -> Dict[str, int]:
    import torch

    from ctrl_world_ros.model.world_model import COMPONENTS, CtrlWorldModel

    # Text weights live outside the model (a CLIP folder), so counting needs no text.
    counted = dataclasses.replace(config, text=TextConfig()) if config.text.enabled else config
    with torch.device('meta'):
        model = CtrlWorldModel(counted)
    counts = {name: model.parameter_count(name) for name in COMPONENTS}
    counts['total'] = model.parameter_count()
    counts['trainable'] = model.parameter_count(trainable_only=True)
    return counts


def _info(args: argparse.Namespace) -> int:
    target = args.target
    path = Path(target)
    data: Dict[str, Any]
    if path.is_dir():
        from ctrl_world_ros.model.checkpoint import read_config, read_metadata

        metadata = read_metadata(path)
        config = read_config(path)
        data = {'source': 'checkpoint', 'folder': str(path),
                'metadata': {key: metadata.get(key) for key in
                             ('created_utc', 'dtype', 'parameter_count', 'libraries')}}
        user = metadata.get('user') or {}
        if 'importer' in user:
            data['metadata']['imported_from'] = user.get('source')
    elif target in config_names():
        config = get_config(target)
        data = {'source': 'config'}
    else:
        raise ValueError(f'{target!r} is neither a checkpoint folder nor a config name '
                         f'(known: {", ".join(config_names())})')
    data['config'] = _config_summary(config)
    data['parameters'] = _parameter_counts(config)
    _print_json(data)
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``model`` command group to ``subparsers``; return its parser."""
    parser = subparsers.add_parser(
        'model', help='world model checkpoints: official import, key coverage, info',
        description='World model checkpoints: import the official Ctrl-World release, '
                    'report its key coverage, summarise a model.')
    commands = parser.add_subparsers(dest='model_command', required=True, metavar='ACTION')

    imp = commands.add_parser(
        'import-official', help='convert the official checkpoint-10000.pt to our format',
        description='Convert the official Ctrl-World state dict (.pt, loaded with '
                    'weights_only=True: files that need code execution are refused) into '
                    'a ctrl_world_ros checkpoint folder.')
    imp.add_argument('--checkpoint', required=True, metavar='PT',
                     help='the official .pt state dict')
    imp.add_argument('--out', required=True, metavar='DIR',
                     help='output checkpoint folder (new or empty)')
    imp.add_argument('--svd-folder', metavar='DIR',
                     help='SVD img2vid folder (diffusers layout), checked against the config')
    imp.add_argument('--clip-folder', metavar='DIR',
                     help='CLIP ViT-B/32 folder: text config + tokenizer (turns text on)')
    imp.add_argument('--dtype', default='bfloat16', metavar='DTYPE',
                     help='bfloat16, float16 or float32: dtype of the floating tensors '
                          '(default: %(default)s)')
    imp.add_argument('--config', default='svd', choices=config_names(),
                     help='our config the weights are for (default: %(default)s)')
    imp.set_defaults(handler=_import_official)

    cov = commands.add_parser(
        'key-coverage', help='print the official -> ours key coverage report (JSON)',
        description='Rebuild the official state dict on the meta device (no memory), map '
                    'it onto our svd model and print the counts as JSON; exit 1 when the '
                    'mapping is incomplete.')
    cov.add_argument('--no-text', action='store_true',
                     help='leave the CLIP text encoder out of the official spec')
    cov.set_defaults(handler=_key_coverage)

    info = commands.add_parser(
        'info', help='config summary and parameter counts (JSON)',
        description='Summarise a checkpoint folder or a registered config: frame layout '
                    'and parameter counts per component.')
    info.add_argument('target', metavar='DIR|CONFIG_NAME',
                      help=f'a checkpoint folder or one of {", ".join(config_names())}')
    info.set_defaults(handler=_info)
    return parser
