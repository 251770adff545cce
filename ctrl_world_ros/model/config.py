"""Typed, frozen configuration of the Ctrl-World world model and a registry of named sizes.

``UNetConfig`` maps 1:1 onto the constructor of diffusers'
``UNetSpatioTemporalConditionModel``; ``VAEConfig`` picks and sizes the frame autoencoder;
``TextConfig`` says whether a CLIP text embedding is added to the pose tokens;
``WorldModelConfig`` ties them to the frame layout (views, history, future frames) and to
the diffusion training constants of the reference code.

Registered sizes (see :func:`get_config`):

* ``svd``: the official Ctrl-World size (SVD img2vid UNet, 1.525 B parameters, SVD VAE,
  three 192x320 views). A GPU configuration.
* ``default``: a small model for a 2-core laptop CPU (three 64x96 views).
* ``tiny``: the smallest model that exercises every code path, for tests.
"""

import dataclasses
import difflib
import json
import math
import types
from typing import Any, Callable, Dict, Mapping, Optional, Tuple, Type, TypeVar

from ctrl_world_ros.model.droid_stats import DROID_POSE_P01, DROID_POSE_P99

#: The UNet down/up block kinds diffusers' spatio-temporal UNet accepts.
DOWN_BLOCK_TYPES = ('CrossAttnDownBlockSpatioTemporal', 'DownBlockSpatioTemporal')
UP_BLOCK_TYPES = ('CrossAttnUpBlockSpatioTemporal', 'UpBlockSpatioTemporal')
#: The spatio-temporal blocks normalise with a hard-wired GroupNorm of 32 groups.
UNET_NORM_GROUPS = 32
#: SVD's added time ids: (fps, motion_bucket_id, noise_aug_strength).
NUM_ADDED_TIME_IDS = 3
#: ``svd_temporal``: AutoencoderKLTemporalDecoder (SVD); ``kl``: a plain AutoencoderKL.
VAE_KINDS = ('svd_temporal', 'kl')
#: CLIP ViT-B/32 ``text_embeds`` width.
CLIP_TEXT_EMBED_DIM = 512


def _fail(cls_name: str, field: str, value: Any, expected: str) -> None:
    raise ValueError(f'{cls_name}.{field} must be {expected}, got {value!r}')


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_int(cls_name: str, field: str, value: Any, minimum: int = 1) -> None:
    if not _is_int(value) or value < minimum:
        _fail(cls_name, field, value, f'an integer >= {minimum}')


def _check_float(cls_name: str, field: str, value: Any, minimum: float = -math.inf,
                 maximum: float = math.inf) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not minimum <= value <= maximum:
        _fail(cls_name, field, value, f'a finite number in [{minimum}, {maximum}]')


def _as_tuple(instance: Any, field: str) -> tuple:
    """Freeze a list-valued field of a frozen dataclass into a tuple (JSON gives lists)."""
    value = getattr(instance, field)
    if isinstance(value, list):
        value = tuple(value)
        object.__setattr__(instance, field, value)
    return value


def _plain(value: Any) -> Any:
    """Turn tuples (recursively) into lists so the dict is exactly what JSON returns."""
    if isinstance(value, (tuple, list)):
        return [_plain(item) for item in value]
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    return value


def _check_keys(cls: type, data: Mapping[str, Any], extra: Tuple[str, ...] = ()) -> None:
    if not isinstance(data, Mapping):
        raise ValueError(f'{cls.__name__} needs a mapping, got {data!r}')
    known = {field.name for field in dataclasses.fields(cls)} | set(extra)
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f'unknown {cls.__name__} keys {unknown}; known: {sorted(known)}')


_Flat = TypeVar('_Flat', bound='_FlatConfig')


class _FlatConfig:
    """The dict round trip of a config dataclass of plain-valued fields (no nested config)."""

    def to_dict(self) -> Dict[str, Any]:
        """Return a JSON-ready dict (lists for tuples)."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls: Type[_Flat], data: Mapping[str, Any]) -> _Flat:
        """Build from :meth:`to_dict` output; unknown keys raise ValueError."""
        _check_keys(cls, data)
        return cls(**data)


@dataclasses.dataclass(frozen=True)
class UNetConfig(_FlatConfig):
    """Constructor arguments of diffusers' ``UNetSpatioTemporalConditionModel``.

    The defaults are diffusers' defaults, i.e. the SVD img2vid UNet (1.525 B parameters).
    ``in_channels`` is twice the latent channels (noisy frame + condition frame) and
    ``cross_attention_dim`` is the width D of the per-frame pose tokens.
    """

    sample_size: Optional[int] = None
    in_channels: int = 8
    out_channels: int = 4
    down_block_types: Tuple[str, ...] = (
        'CrossAttnDownBlockSpatioTemporal',
        'CrossAttnDownBlockSpatioTemporal',
        'CrossAttnDownBlockSpatioTemporal',
        'DownBlockSpatioTemporal',
    )
    up_block_types: Tuple[str, ...] = (
        'UpBlockSpatioTemporal',
        'CrossAttnUpBlockSpatioTemporal',
        'CrossAttnUpBlockSpatioTemporal',
        'CrossAttnUpBlockSpatioTemporal',
    )
    block_out_channels: Tuple[int, ...] = (320, 640, 1280, 1280)
    addition_time_embed_dim: int = 256
    projection_class_embeddings_input_dim: int = 768
    layers_per_block: int = 2
    cross_attention_dim: int = 1024
    transformer_layers_per_block: int = 1
    num_attention_heads: Tuple[int, ...] = (5, 10, 20, 20)

    def __post_init__(self):
        """Validate the fields; raise ValueError quoting the bad value."""
        name = type(self).__name__
        for field in ('down_block_types', 'up_block_types', 'block_out_channels'):
            _as_tuple(self, field)
        if _is_int(self.num_attention_heads):
            object.__setattr__(self, 'num_attention_heads',
                               (self.num_attention_heads,) * len(self.block_out_channels))
        _as_tuple(self, 'num_attention_heads')
        if self.sample_size is not None:
            _check_int(name, 'sample_size', self.sample_size)
        for field in ('in_channels', 'out_channels', 'addition_time_embed_dim',
                      'projection_class_embeddings_input_dim', 'layers_per_block',
                      'cross_attention_dim', 'transformer_layers_per_block'):
            _check_int(name, field, getattr(self, field))
        levels = len(self.block_out_channels)
        if levels < 1:
            _fail(name, 'block_out_channels', self.block_out_channels, 'a non-empty tuple')
        for field, allowed in (('down_block_types', DOWN_BLOCK_TYPES),
                               ('up_block_types', UP_BLOCK_TYPES)):
            value = getattr(self, field)
            if len(value) != levels or any(kind not in allowed for kind in value):
                _fail(name, field, value, f'{levels} names out of {allowed}')
        if len(self.num_attention_heads) != levels:
            _fail(name, 'num_attention_heads', self.num_attention_heads,
                  f'{levels} head counts (one per block)')
        for channels, heads in zip(self.block_out_channels, self.num_attention_heads):
            if not _is_int(channels) or channels < 1 or channels % UNET_NORM_GROUPS:
                _fail(name, 'block_out_channels', self.block_out_channels,
                      f'positive multiples of {UNET_NORM_GROUPS} (GroupNorm groups)')
            if not _is_int(heads) or heads < 1 or channels % heads:
                _fail(name, 'num_attention_heads', self.num_attention_heads,
                      'positive divisors of the matching block_out_channels')
        expected = NUM_ADDED_TIME_IDS * self.addition_time_embed_dim
        if self.projection_class_embeddings_input_dim != expected:
            _fail(name, 'projection_class_embeddings_input_dim',
                  self.projection_class_embeddings_input_dim,
                  f'{NUM_ADDED_TIME_IDS} x addition_time_embed_dim = {expected}')

    @property
    def downsample_factor(self) -> int:
        """Spatial reduction between the UNet's first and last level (2 per downsampler)."""
        return 2 ** (len(self.block_out_channels) - 1)

    def diffusers_kwargs(self) -> Dict[str, Any]:
        """Keyword arguments for ``UNetSpatioTemporalConditionModel(**kwargs)``."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class VAEConfig(_FlatConfig):
    """The per-view frame autoencoder.

    ``kind='svd_temporal'`` builds diffusers' ``AutoencoderKLTemporalDecoder`` (the SVD VAE,
    whose decoder mixes the frames of one clip); ``kind='kl'`` builds a small plain
    ``AutoencoderKL`` (frames decoded independently). The spatial reduction is
    ``2 ** (len(block_out_channels) - 1)``; latents are multiplied by ``scaling_factor``.
    The defaults are the SVD VAE (stabilityai/stable-video-diffusion-img2vid ``vae``).
    """

    kind: str = 'svd_temporal'
    latent_channels: int = 4
    block_out_channels: Tuple[int, ...] = (128, 256, 512, 512)
    layers_per_block: int = 2
    norm_num_groups: int = 32
    mid_block_attention: bool = True
    scaling_factor: float = 0.18215
    sample_size: int = 768

    def __post_init__(self):
        """Validate the fields; raise ValueError quoting the bad value."""
        name = type(self).__name__
        _as_tuple(self, 'block_out_channels')
        if self.kind not in VAE_KINDS:
            _fail(name, 'kind', self.kind, f'one of {VAE_KINDS}')
        for field in ('latent_channels', 'layers_per_block', 'norm_num_groups', 'sample_size'):
            _check_int(name, field, getattr(self, field))
        if not isinstance(self.mid_block_attention, bool):
            _fail(name, 'mid_block_attention', self.mid_block_attention, 'a bool')
        _check_float(name, 'scaling_factor', self.scaling_factor, minimum=1e-6)
        channels = self.block_out_channels
        if not channels or any(not _is_int(c) or c < 1 or c % self.norm_num_groups
                               for c in channels):
            _fail(name, 'block_out_channels', channels,
                  f'a non-empty tuple of positive multiples of norm_num_groups '
                  f'({self.norm_num_groups})')
        if self.kind == 'svd_temporal':
            # The temporal decoder hard-wires 32 groups and its mid-block attention.
            if self.norm_num_groups != UNET_NORM_GROUPS:
                _fail(name, 'norm_num_groups', self.norm_num_groups,
                      f'{UNET_NORM_GROUPS} for kind svd_temporal')
            if not self.mid_block_attention:
                _fail(name, 'mid_block_attention', self.mid_block_attention,
                      'True for kind svd_temporal')

    @property
    def downsample_factor(self) -> int:
        """Pixels per latent cell along each image axis."""
        return 2 ** (len(self.block_out_channels) - 1)


@dataclasses.dataclass(frozen=True)
class TextConfig:
    """Optional language conditioning: a CLIP text embedding added to every pose token.

    ``encoder_path`` is a local folder holding a ``transformers`` CLIPTextModelWithProjection
    and its tokenizer (CLIP ViT-B/32 in the reference); ``None`` turns text conditioning
    off. ``embedding_dim`` is the width of ``text_embeds`` (512 for ViT-B/32).
    """

    encoder_path: Optional[str] = None
    embedding_dim: int = CLIP_TEXT_EMBED_DIM

    def __post_init__(self):
        """Validate the fields; raise ValueError quoting the bad value."""
        name = type(self).__name__
        if self.encoder_path is not None and (not isinstance(self.encoder_path, str)
                                              or not self.encoder_path):
            _fail(name, 'encoder_path', self.encoder_path, 'None or a non-empty path string')
        _check_int(name, 'embedding_dim', self.embedding_dim)

    @property
    def enabled(self) -> bool:
        """Return True when a text encoder is configured."""
        return self.encoder_path is not None

    def to_dict(self) -> Dict[str, Any]:
        """Return a JSON-ready dict; ``enabled`` is included for readers, derived on load."""
        data = dataclasses.asdict(self)
        data['enabled'] = self.enabled
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'TextConfig':
        """Build from :meth:`to_dict` output; an ``enabled`` that disagrees raises ValueError."""
        _check_keys(cls, data, extra=('enabled',))
        fields = {key: value for key, value in data.items() if key != 'enabled'}
        config = cls(**fields)
        if 'enabled' in data and data['enabled'] != config.enabled:
            raise ValueError(
                f'TextConfig.enabled is {data["enabled"]!r} but encoder_path is '
                f'{config.encoder_path!r} (enabled means a path is set)')
        return config


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """The whole world model: frame layout, conditioning and the diffusion constants.

    A chunk holds ``num_history`` clean past frames followed by ``num_future`` predicted
    frames. With ``future_includes_current`` (the official layout) the first future frame
    is the current observation and is the condition frame, so a chunk shows
    ``num_future - 1`` new frames; without it the last history frame is the current
    observation (the condition frame) and all ``num_future`` frames are new. Each
    frame is ``num_views`` camera views of ``view_height`` x ``view_width`` RGB pixels,
    encoded per view and stacked along the latent height. Poses are ``pose_dim``-D
    (xyz m, euler xyz rad, gripper 0..1), normalised with ``pose_low`` / ``pose_high``.

    Training constants follow the reference: ``ln(sigma) ~ N(train_p_mean, train_p_std^2)``,
    history noise ``sigma_h ~ N(0, history_noise_std^2)`` per history frame, condition-frame
    noise ``sigma_c ~ U(0, condition_noise_max)``, and ``condition_dropout`` of the samples
    trained with the unconditional (all-zero) tokens. ``history_condition_zero`` zeroes the
    condition channels of the history frames (reference default: False, the condition frame
    is concatenated to every frame). ``fps``, ``motion_bucket_id`` and
    ``noise_aug_strength`` are SVD's added time ids (the reference trains with 7, 127, 0.0).
    ``frame_conditioning`` False is the paper's ablation without frame-level conditioning:
    every frame gets the same token, the mean of the chunk's frame tokens.
    """

    name: str
    view_height: int
    view_width: int
    pose_hidden: int
    unet: UNetConfig
    vae: VAEConfig
    text: TextConfig = TextConfig()
    num_views: int = 3
    num_history: int = 6
    num_future: int = 5
    pose_dim: int = 7
    pose_low: Tuple[float, ...] = DROID_POSE_P01
    pose_high: Tuple[float, ...] = DROID_POSE_P99
    fps: int = 7
    motion_bucket_id: int = 127
    noise_aug_strength: float = 0.0
    history_noise_std: float = 0.3
    condition_noise_max: float = 0.2
    condition_dropout: float = 0.05
    train_p_mean: float = 0.7
    train_p_std: float = 1.6
    history_condition_zero: bool = False
    future_includes_current: bool = True
    frame_conditioning: bool = True

    def __post_init__(self):
        """Validate the fields; raise ValueError quoting the bad value."""
        name = type(self).__name__
        if not isinstance(self.name, str) or not self.name:
            _fail(name, 'name', self.name, 'a non-empty string')
        for field, kind in (('unet', UNetConfig), ('vae', VAEConfig), ('text', TextConfig)):
            if not isinstance(getattr(self, field), kind):
                _fail(name, field, getattr(self, field), f'a {kind.__name__}')
        for field in ('view_height', 'view_width', 'pose_hidden', 'num_views', 'num_history',
                      'num_future', 'pose_dim'):
            _check_int(name, field, getattr(self, field))
        for field in ('fps', 'motion_bucket_id'):
            _check_int(name, field, getattr(self, field), minimum=0)
        for field in ('pose_low', 'pose_high'):
            values = _as_tuple(self, field)
            if len(values) != self.pose_dim:
                _fail(name, field, values, f'{self.pose_dim} numbers (pose_dim)')
            for value in values:
                _check_float(name, field, value)
        for low, high in zip(self.pose_low, self.pose_high):
            if not high > low:
                _fail(name, 'pose_high', self.pose_high, 'above pose_low in every dimension')
        _check_float(name, 'noise_aug_strength', self.noise_aug_strength, minimum=0.0)
        _check_float(name, 'history_noise_std', self.history_noise_std, minimum=0.0)
        _check_float(name, 'condition_noise_max', self.condition_noise_max, minimum=0.0)
        _check_float(name, 'condition_dropout', self.condition_dropout, 0.0, 1.0)
        _check_float(name, 'train_p_mean', self.train_p_mean)
        _check_float(name, 'train_p_std', self.train_p_std, minimum=0.0)
        for flag in ('history_condition_zero', 'future_includes_current', 'frame_conditioning'):
            if not isinstance(getattr(self, flag), bool):
                _fail(name, flag, getattr(self, flag), 'a bool')
        latent = self.vae.latent_channels
        if self.unet.in_channels != 2 * latent:
            _fail(name, 'unet.in_channels', self.unet.in_channels,
                  f'2 x vae.latent_channels = {2 * latent} (noisy frame + condition frame)')
        if self.unet.out_channels != latent:
            _fail(name, 'unet.out_channels', self.unet.out_channels,
                  f'vae.latent_channels = {latent}')
        vae_factor = self.vae.downsample_factor
        for field in ('view_height', 'view_width'):
            if getattr(self, field) % vae_factor:
                _fail(name, field, getattr(self, field),
                      f'a multiple of the VAE downsampling factor {vae_factor}')
        unet_factor = self.unet.downsample_factor
        for field, value in (('view_height', self.latent_height),
                             ('view_width', self.latent_width)):
            if value % unet_factor:
                _fail(name, field, getattr(self, field),
                      f'a multiple of {vae_factor * unet_factor} (the latent, {value}, must '
                      f'divide by the UNet downsampling factor {unet_factor})')

    @property
    def frame_token_dim(self) -> int:
        """Width D of one frame's pose token (the UNet cross-attention width)."""
        return self.unet.cross_attention_dim

    @property
    def num_frames(self) -> int:
        """Frames the UNet sees per chunk: history + future."""
        return self.num_history + self.num_future

    @property
    def latent_channels(self) -> int:
        """Channels C of a latent frame."""
        return self.vae.latent_channels

    @property
    def latent_height(self) -> int:
        """Latent height h of one view."""
        return self.view_height // self.vae.downsample_factor

    @property
    def latent_width(self) -> int:
        """Latent width w of one view (also of the stacked latent)."""
        return self.view_width // self.vae.downsample_factor

    @property
    def stacked_latent_height(self) -> int:
        """Height V*h of the latent with the views stacked along the height."""
        return self.num_views * self.latent_height

    def to_dict(self) -> Dict[str, Any]:
        """Return a JSON-ready nested dict."""
        data = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            data[field.name] = value.to_dict() if hasattr(value, 'to_dict') else _plain(value)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'WorldModelConfig':
        """Build from :meth:`to_dict` output; unknown keys raise ValueError."""
        _check_keys(cls, data)
        fields = dict(data)
        for key, kind in (('unet', UNetConfig), ('vae', VAEConfig), ('text', TextConfig)):
            if key in fields and isinstance(fields[key], Mapping):
                fields[key] = kind.from_dict(fields[key])
        return cls(**fields)

    def to_json(self, indent: Optional[int] = 2) -> str:
        """Serialise to a JSON string (exactly invertible by :meth:`from_json`)."""
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_json(cls, text: str) -> 'WorldModelConfig':
        """Parse :meth:`to_json` output."""
        return cls.from_dict(json.loads(text))


def _svd_config() -> WorldModelConfig:
    """Return the official Ctrl-World size (reference ``config.py`` + SVD img2vid)."""
    return WorldModelConfig(
        name='svd',
        view_height=192,
        view_width=320,
        pose_hidden=1024,
        unet=UNetConfig(sample_size=96),
        vae=VAEConfig(),
    )


def _default_config() -> WorldModelConfig:
    """Return the small CPU model: 3 views of 64x96, latent 4x8x12 per view, 2-level UNet.

    Attention (self, cross and temporal) runs at the coarse level only, in the down block
    and the mid block: on a 2-core CPU the up-path attention cost a third of the forward.
    """
    return WorldModelConfig(
        name='latent_default',
        future_includes_current=False,
        view_height=64,
        view_width=96,
        pose_hidden=256,
        unet=UNetConfig(
            down_block_types=('DownBlockSpatioTemporal', 'CrossAttnDownBlockSpatioTemporal'),
            up_block_types=('UpBlockSpatioTemporal', 'UpBlockSpatioTemporal'),
            block_out_channels=(32, 64),
            addition_time_embed_dim=32,
            projection_class_embeddings_input_dim=96,
            layers_per_block=1,
            cross_attention_dim=256,
            num_attention_heads=(1, 2),
        ),
        vae=VAEConfig(
            kind='kl',
            block_out_channels=(16, 32, 32, 32),
            layers_per_block=1,
            norm_num_groups=16,
            sample_size=96,
        ),
    )


def _tiny_config() -> WorldModelConfig:
    """Return the smallest useful model (tests): 2 history + 3 future frames, 16x24 views.

    The latent of one view is 4x6; the UNet has one downsampling level.
    """
    return WorldModelConfig(
        name='tiny',
        future_includes_current=False,
        view_height=16,
        view_width=24,
        pose_hidden=32,
        num_history=2,
        num_future=3,
        unet=UNetConfig(
            down_block_types=('CrossAttnDownBlockSpatioTemporal', 'DownBlockSpatioTemporal'),
            up_block_types=('UpBlockSpatioTemporal', 'CrossAttnUpBlockSpatioTemporal'),
            block_out_channels=(32, 32),
            addition_time_embed_dim=8,
            projection_class_embeddings_input_dim=24,
            layers_per_block=1,
            cross_attention_dim=32,
            num_attention_heads=(1, 1),
        ),
        vae=VAEConfig(
            kind='kl',
            block_out_channels=(8, 8, 8),
            layers_per_block=1,
            norm_num_groups=8,
            mid_block_attention=False,
            sample_size=24,
        ),
    )


def _ablation(name: str, **changes: Any) -> Callable[[], WorldModelConfig]:
    """Return the factory of an ablation of ``default`` (same size, same training)."""
    def build() -> WorldModelConfig:
        return dataclasses.replace(_default_config(), name=name, **changes)
    build.__doc__ = f'Return the {name} ablation of the default config: {changes}.'
    return build


_REGISTRY: Mapping[str, Callable[[], WorldModelConfig]] = types.MappingProxyType({
    'svd': _svd_config,
    'latent_default': _default_config,
    'tiny': _tiny_config,
    # The paper's ablations of the default model (quality evaluation, issue 6).
    'latent_default_no_memory': _ablation('latent_default_no_memory', num_history=1),
    'latent_default_chunk_token': _ablation('latent_default_chunk_token',
                                            frame_conditioning=False),
    'latent_default_single_view': _ablation('latent_default_single_view', num_views=1),
})


def config_names() -> Tuple[str, ...]:
    """Names accepted by :func:`get_config`."""
    return tuple(_REGISTRY)


def registered(registry: Mapping[str, Callable[[], Any]], name: str, what: str) -> Any:
    """Return ``registry[name]()``; an unknown name raises ValueError naming the closest."""
    factory = registry.get(name)
    if factory is None:
        close = difflib.get_close_matches(str(name), list(registry), n=1)
        hint = f'; did you mean {close[0]!r}?' if close else ''
        raise ValueError(f'unknown {what} {name!r}{hint} (known: {", ".join(registry)})')
    return factory()


def get_config(name: str) -> WorldModelConfig:
    """Return the registered config ``name``; an unknown name raises ValueError with a hint."""
    return registered(_REGISTRY, name, 'world model config')
