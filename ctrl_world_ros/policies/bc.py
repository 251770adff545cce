"""A small image-based behaviour-cloning policy: views, joints and instruction -> a chunk.

:class:`BCNetwork` maps one observation to a chunk of DROID actions:

- each view, resized to ``image_height x image_width`` (cv2 area interpolation), goes
  through one conv encoder shared by the views (stride-2 3x3 convs, GroupNorm, SiLU); a
  learned per-view embedding is added after the first stage so the shared encoder can
  tell the views apart; the last feature map is summarised by its spatial-softmax
  keypoints (expected x, y per channel) and its mean, then projected to
  ``view_features`` values per view;
- the joints are normalised as ``(q - DROID reset pose) / JOINT_SCALE`` and the gripper
  as ``2 g - 1``; with ``flange_input`` the flange pose from the joints (forward
  kinematics: position / PLANE_SCALE and the rotation's first two columns) joins them;
- the instruction is a bag of words: lower-case words looked up in ``vocabulary``
  (unknown words map to an ``<unk>`` token), embedded and mean-pooled; with ``film``
  it also scales and shifts the features of every conv stage;
- with ``blob_features``, the colour-blob features of the views
  (:mod:`~ctrl_world_ros.policies.blob_features`: per view, colour and blob slot the
  centroid, size and presence of the largest blobs, computed from the full-resolution
  images) join the input; ``use_images=False`` drops the conv encoder (features only);
  ``blob_heads`` instruction-driven colour selections are added: each head turns the
  instruction embedding into softmax weights over the colours and appends the weighted
  mean of the colours' blob features (e.g. "the red block" selects red's features);
- an MLP on the concatenation predicts ``chunk`` actions: 7 velocities through tanh
  (in [-1, 1]) and the gripper position through a sigmoid (0 open .. 1 closed).

:class:`BCPolicy` runs a network as a :class:`~ctrl_world_ros.policies.base.Policy`;
:func:`save_bc` / :func:`load_bc` write and read a checkpoint folder (``config.json``,
``model.safetensors``, ``metadata.json``; no pickle). Training: ``training/bc.py``; demonstrations:
``training/demonstrations.py``.
"""

from dataclasses import asdict, dataclass
import datetime
import json
from pathlib import Path
import re
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple, Union

import numpy as np
from safetensors import safe_open, SafetensorError
from safetensors.torch import load_file, save_file
import torch

from ctrl_world_ros.data.episode_frames import resize_views
from ctrl_world_ros.policies.base import (ACTION_DIM, CameraCalibration, Policy,
                                          PolicyObservation)
from ctrl_world_ros.policies.blob_features import (blob_features, check_colors,
                                                   FEATURE_COLORS, feature_count,
                                                   PLANE_SCALE)
from ctrl_world_ros.robot.description import ARM_DOF, DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.robot.validation import check_int

VIEWS = ('exterior_1', 'exterior_2', 'wrist')
"""The views a DROID observation may hold (``PolicyObservation.images`` keys)."""

JOINT_SCALE = 0.5
"""Joint normalisation: (q - DROID reset pose) / JOINT_SCALE, rad."""

FLANGE_FEATURES = 9
"""Inputs of ``flange_input``: position (3) and the rotation's first two columns (6)."""

PAD_TOKEN = 0
"""Token id of an empty word slot (ignored by the mean)."""

UNKNOWN_TOKEN = 1
"""Token id of a word outside the vocabulary (``<unk>``)."""

FORMAT_NAME = 'ctrl_world_ros.bc_policy'
FORMAT_VERSION = 1
CONFIG_FILE = 'config.json'
WEIGHTS_FILE = 'model.safetensors'
METADATA_FILE = 'metadata.json'

PathLike = Union[str, Path]
_WORD = re.compile(r'[a-z0-9]+')


def instruction_words(instruction: str) -> Tuple[str, ...]:
    """Return the lower-case words (letters and digits) of ``instruction``."""
    return tuple(_WORD.findall(str(instruction).lower()))


def build_vocabulary(instructions: Iterable[str]) -> Tuple[str, ...]:
    """Return the sorted distinct words of ``instructions`` (a :class:`BCConfig` vocabulary)."""
    return tuple(sorted({word for text in instructions for word in instruction_words(text)}))


@dataclass(frozen=True)
class BCConfig:
    """Architecture and input layout of a :class:`BCNetwork`.

    Attributes:
        image_height: policy input height, pixels (every view is resized to it).
        image_width: policy input width, pixels.
        views: views fed to the network, in order (subset of ``VIEWS``).
        chunk: actions predicted per observation (15 = 1 s at 15 Hz).
        execute: actions returned per :meth:`BCPolicy.infer` (the first of the chunk).
        channels: output channels of the conv stages (each halves the resolution).
        view_features: features per view after the encoder.
        hidden: width of the two hidden layers of the action MLP.
        word_dim: size of a word embedding.
        vocabulary: the known instruction words (built from the training instructions;
            see :func:`build_vocabulary`); others map to ``<unk>``.
        max_words: words of an instruction used at most (the rest are dropped).
        film: the instruction also scales and shifts the features of every conv stage
            (FiLM), so the encoder can look for the instructed objects.
        blob_features: the colour-blob features of the views (computed from the
            full-resolution images, see :mod:`~ctrl_world_ros.policies.blob_features`)
            are an input too.
        blob_colors: the colours of the blob features (scene colours).
        blob_count: blob slots per view and colour (the largest blobs).
        use_images: the views go through the conv encoder; False needs ``blob_features``
            (the network then sees the views only through the blob features).
        blob_heads: instruction-driven colour selections of the blob features (0: none;
            each adds ``views x blob_count x values`` inputs).
        flange_input: the flange pose from forward kinematics of the joints is an input
            (position / ``PLANE_SCALE``, comparable with calibrated blob points, and the
            first two columns of its rotation).
        blob_calibrated: the blob features also hold each centroid's point on the table
            plane (base frame) from the observation's camera calibration (the exterior
            views; zeros where an observation has none).

    """

    image_height: int = 48
    image_width: int = 80
    views: Tuple[str, ...] = VIEWS
    chunk: int = 15
    execute: int = 15
    channels: Tuple[int, ...] = (16, 32, 64)
    view_features: int = 64
    hidden: int = 256
    word_dim: int = 32
    vocabulary: Tuple[str, ...] = ()
    max_words: int = 16
    film: bool = False
    blob_features: bool = False
    blob_colors: Tuple[str, ...] = FEATURE_COLORS
    blob_count: int = 3
    use_images: bool = True
    blob_heads: int = 0
    blob_calibrated: bool = False
    flange_input: bool = False

    def __post_init__(self) -> None:
        """Validate every field (sequences are stored as tuples)."""
        for name in ('views', 'channels', 'vocabulary'):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, Iterable):
                raise ValueError(f'{name} must be a sequence, got {value!r}')
            object.__setattr__(self, name, tuple(value))
        check_int('chunk', self.chunk, 1)
        check_int('execute', self.execute, 1)
        if self.execute > self.chunk:
            raise ValueError(f'execute must be <= chunk ({self.chunk}), got {self.execute!r}')
        for name in ('view_features', 'hidden', 'word_dim', 'max_words'):
            check_int(name, getattr(self, name), 1)
        if not self.channels:
            raise ValueError('channels must name at least one conv stage')
        for value in self.channels:
            check_int('each of channels', value, 1)
        smallest = 2 ** len(self.channels)
        check_int('image_height', self.image_height, smallest)
        check_int('image_width', self.image_width, smallest)
        unknown = [view for view in self.views if view not in VIEWS]
        if not self.views or unknown or len(set(self.views)) != len(self.views):
            raise ValueError(f'views must be distinct names out of {VIEWS}, got {self.views!r}')
        for word in self.vocabulary:
            if not isinstance(word, str) or instruction_words(word) != (word,):
                raise ValueError(f'vocabulary words must be lower-case words of letters and '
                                 f'digits, got {word!r}')
        if len(set(self.vocabulary)) != len(self.vocabulary):
            raise ValueError('vocabulary words repeat')
        for name in ('film', 'blob_features', 'use_images', 'blob_calibrated',
                     'flange_input'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')
        object.__setattr__(self, 'blob_colors', check_colors(self.blob_colors))
        check_int('blob_count', self.blob_count, 1)
        check_int('blob_heads', self.blob_heads, 0)
        for name in ('blob_heads', 'blob_calibrated'):
            if getattr(self, name) and not self.blob_features:
                raise ValueError(f'{name} needs blob_features=True')
        if not (self.use_images or self.blob_features):
            raise ValueError('use_images=False needs blob_features=True (the network must '
                             'see the views somehow)')

    def to_dict(self) -> Dict[str, Any]:
        """Return a JSON-ready dict (inverse of :meth:`from_dict`)."""
        return {key: list(value) if isinstance(value, tuple) else value
                for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'BCConfig':
        """Build a config from :meth:`to_dict` output.

        Raises:
            ValueError: unknown or invalid fields.

        """
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f'unknown BCConfig field(s) {unknown}')
        return cls(**dict(data))

    @property
    def blob_dim(self) -> int:
        """Return the length of the blob-feature input (0 without ``blob_features``)."""
        if not self.blob_features:
            return 0
        return feature_count(self.views, self.blob_colors, self.blob_count,
                             self.blob_calibrated)

    def blobs(self, images: Mapping[str, np.ndarray],
              calibrations: Optional[Mapping[str, CameraCalibration]] = None) -> np.ndarray:
        """Return the blob features float32 [blob_dim] of one observation's views.

        ``calibrations`` (view -> calibration) is used with ``blob_calibrated`` only.
        """
        return blob_features(images, self.views, self.blob_colors, self.blob_count,
                             calibrations=dict(calibrations or {})
                             if self.blob_calibrated else None)

    def tokens(self, instruction: str) -> np.ndarray:
        """Return the token ids [max_words] int64 of ``instruction`` (0-padded).

        Word w of the vocabulary is id w + 2; ids 0 and 1 are padding and ``<unk>``.
        """
        index = {word: number + 2 for number, word in enumerate(self.vocabulary)}
        words = instruction_words(instruction)[:self.max_words]
        ids = np.full(self.max_words, PAD_TOKEN, np.int64)
        ids[:len(words)] = [index.get(word, UNKNOWN_TOKEN) for word in words]
        return ids


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """Return uint8 views [B, V, H, W, 3] as float [B, V, 3, H, W] in [0, 1]."""
    array = torch.from_numpy(np.ascontiguousarray(images))
    return array.permute(0, 1, 4, 2, 3).float().div_(255.0)


class _SpatialSummary(torch.nn.Module):
    """Feature map [N, C, h, w] -> spatial-softmax keypoints and mean, [N, 3 C]."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        count, channels, height, width = features.shape
        weights = torch.softmax(features.flatten(2), dim=-1).view(count, channels, height,
                                                                  width)
        ys = torch.linspace(-1.0, 1.0, height, dtype=features.dtype, device=features.device)
        xs = torch.linspace(-1.0, 1.0, width, dtype=features.dtype, device=features.device)
        x = (weights.sum(2) * xs).sum(-1)
        y = (weights.sum(3) * ys).sum(-1)
        return torch.cat([x, y, features.mean((2, 3))], dim=1)


class BCNetwork(torch.nn.Module):
    """Views, joints, gripper and instruction tokens -> a chunk of DROID actions.

    Args:
        config: the architecture (validated).

    """

    def __init__(self, config: BCConfig) -> None:
        """Build the layers of ``config`` (weights initialised by torch's global RNG)."""
        super().__init__()
        if not isinstance(config, BCConfig):
            raise ValueError(f'config must be a BCConfig, got {config!r}')
        self.config = config
        self.register_buffer('joint_center', torch.tensor(np.array(DROID_RESET_POSE),
                                                          dtype=torch.float32),
                             persistent=False)
        stages = []
        previous = 3
        for channels in config.channels if config.use_images else ():
            groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
            stages.append(torch.nn.Sequential(
                torch.nn.Conv2d(previous, channels, 3, stride=2, padding=1),
                torch.nn.GroupNorm(groups, channels)))
            previous = channels
        self.stages = torch.nn.ModuleList(stages)
        self.view_embedding = self.film = self.view_projection = None
        if config.use_images:
            self.view_embedding = torch.nn.Embedding(len(config.views), config.channels[0])
            torch.nn.init.normal_(self.view_embedding.weight, std=0.1)
            self.film = torch.nn.ModuleList(
                torch.nn.Linear(config.word_dim, 2 * channels) for channels in config.channels
            ) if config.film else None
            for layer in self.film or ():  # start as the identity: scale 1, shift 0
                torch.nn.init.zeros_(layer.weight)
                torch.nn.init.zeros_(layer.bias)
            self.view_projection = torch.nn.Linear(3 * previous, config.view_features)
        self.summary = _SpatialSummary()
        self.word_embedding = torch.nn.Embedding(len(config.vocabulary) + 2, config.word_dim,
                                                 padding_idx=PAD_TOKEN)
        image_features = len(config.views) * config.view_features if config.use_images else 0
        self.color_heads = torch.nn.Linear(config.word_dim, config.blob_heads
                                           * len(config.blob_colors)) \
            if config.blob_heads else None
        selected = config.blob_heads * config.blob_dim // len(config.blob_colors)
        self.kinematics = ForwardKinematics(dtype=torch.float32) if config.flange_input \
            else None
        fused = (image_features + config.blob_dim + selected + ARM_DOF + 1 + config.word_dim
                 + (FLANGE_FEATURES if config.flange_input else 0))
        self.head = torch.nn.Sequential(
            torch.nn.LayerNorm(fused), torch.nn.Linear(fused, config.hidden), torch.nn.SiLU(),
            torch.nn.Linear(config.hidden, config.hidden), torch.nn.SiLU(),
            torch.nn.Linear(config.hidden, config.chunk * ACTION_DIM))

    def parameter_count(self) -> int:
        """Return the number of parameters."""
        return sum(p.numel() for p in self.parameters())

    def encode_views(self, images: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """Return per-view features [B, V * view_features].

        Args:
            images: [B, V, 3, H, W] float in [0, 1].
            words: [B, word_dim] instruction embeddings (:meth:`encode_words`).

        """
        batch, views = images.shape[:2]
        if views != len(self.config.views):
            raise ValueError(f'expected {len(self.config.views)} views, got {views}')
        x = (images.flatten(0, 1) - 0.5) / 0.25
        ids = torch.arange(views, device=images.device).repeat(batch)
        for number, stage in enumerate(self.stages):
            x = stage(x)
            if number == 0:
                x = x + self.view_embedding(ids)[:, :, None, None]
            if self.film is not None:
                scale, shift = self.film[number](words).repeat_interleave(views, 0).chunk(2, 1)
                x = x * (1.0 + scale[:, :, None, None]) + shift[:, :, None, None]
            x = torch.nn.functional.silu(x)
        features = torch.nn.functional.silu(self.view_projection(self.summary(x)))
        return features.view(batch, -1)

    def select_colors(self, blobs: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """Return the instruction's colour selections [B, heads * V * blob_count * 4].

        Args:
            blobs: [B, blob_dim] blob features.
            words: [B, word_dim] instruction embeddings (:meth:`encode_words`).

        """
        config = self.config
        colors = len(config.blob_colors)
        per_color = blobs.view(len(blobs), len(config.views), colors, -1)
        weights = torch.softmax(self.color_heads(words).view(len(blobs), -1, colors), dim=-1)
        selected = torch.einsum('bhc,bvcf->bhvf', weights, per_color)
        return selected.flatten(1)

    def encode_words(self, tokens: torch.Tensor) -> torch.Tensor:
        """Return the mean word embedding [B, word_dim] of tokens [B, max_words] (0 = pad)."""
        present = (tokens != PAD_TOKEN).to(self.word_embedding.weight.dtype)
        total = (self.word_embedding(tokens) * present[..., None]).sum(1)
        return total / present.sum(1, keepdim=True).clamp(min=1.0)

    def heads(self, images: Optional[torch.Tensor], joints: torch.Tensor,
              gripper: torch.Tensor, tokens: torch.Tensor,
              blobs: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return velocities [B, chunk, 7] in [-1, 1] and gripper logits [B, chunk].

        Args:
            images: [B, V, 3, H, W] float in [0, 1], views in ``config.views`` order
                (ignored, may be None, without ``use_images``).
            joints: [B, 7] joint positions, rad.
            gripper: [B] gripper positions, 0 open .. 1 closed.
            tokens: [B, max_words] int64 instruction tokens (:meth:`BCConfig.tokens`).
            blobs: [B, blob_dim] blob features (:meth:`BCConfig.blobs`); needed with
                ``blob_features``, else ignored.

        """
        flange = None
        if self.kinematics is not None:
            with torch.no_grad():
                matrix = self.kinematics.flange_matrix(joints.float()).to(joints.dtype)
            flange = torch.cat([matrix[:, :3, 3] / PLANE_SCALE,
                                matrix[:, :3, :2].flatten(1)], dim=1)
        joints = (joints - self.joint_center) / JOINT_SCALE
        state = torch.cat([joints, (2.0 * gripper - 1.0)[:, None]], dim=1)
        if flange is not None:
            state = torch.cat([state, flange], dim=1)
        words = self.encode_words(tokens)
        parts = [self.encode_views(images, words)] if self.config.use_images else []
        if self.config.blob_features:
            if blobs is None or tuple(blobs.shape) != (len(joints), self.config.blob_dim):
                raise ValueError(f'expected blob features [{len(joints)}, '
                                 f'{self.config.blob_dim}], got '
                                 f'{None if blobs is None else tuple(blobs.shape)}')
            blobs = blobs.to(joints.dtype)
            parts.append(blobs)
            if self.color_heads is not None:
                parts.append(self.select_colors(blobs, words))
        fused = torch.cat(parts + [state, words], dim=1)
        out = self.head(fused).view(-1, self.config.chunk, ACTION_DIM)
        return torch.tanh(out[..., :ARM_DOF]), out[..., ARM_DOF]

    def forward(self, images: Optional[torch.Tensor], joints: torch.Tensor,
                gripper: torch.Tensor, tokens: torch.Tensor,
                blobs: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Return actions [B, chunk, 8]: velocities in [-1, 1], gripper in [0, 1].

        Arguments as :meth:`heads`.
        """
        velocity, logit = self.heads(images, joints, gripper, tokens, blobs)
        return torch.cat([velocity, torch.sigmoid(logit)[..., None]], dim=-1)


class BCPolicy(Policy):
    """A :class:`BCNetwork` as a policy: each :meth:`infer` returns ``execute`` actions.

    Args:
        network: the network (put in eval mode; not copied).
        metadata: training facts (data, steps, losses), JSON-ready.

    """

    name = 'bc'

    def __init__(self, network: BCNetwork, metadata: Optional[Mapping[str, Any]] = None
                 ) -> None:
        """Hold ``network`` (eval mode) and its metadata."""
        if not isinstance(network, BCNetwork):
            raise ValueError(f'network must be a BCNetwork, got {type(network).__name__}')
        self.network = network.eval()
        self.metadata = dict(metadata or {})
        self._instruction = ''
        self._tokens: Dict[str, torch.Tensor] = {}

    @property
    def config(self) -> BCConfig:
        """Return the network's configuration."""
        return self.network.config

    def reset(self, instruction: str) -> None:
        """Remember the episode's instruction (used when an observation carries none)."""
        self._instruction = str(instruction)

    def _instruction_tokens(self, instruction: str) -> torch.Tensor:
        if instruction not in self._tokens:
            self._tokens[instruction] = torch.from_numpy(self.config.tokens(instruction))[None]
        return self._tokens[instruction]

    def observation_images(self, observation: PolicyObservation) -> np.ndarray:
        """Return the observation's views as uint8 [V, H, W, 3] at the policy's input size.

        Blob features (with ``blob_features``) are computed from ``observation.images``
        at their own resolution, not from these resized views.

        Raises:
            ValueError: a view of ``config.views`` is missing.

        """
        missing = [view for view in self.config.views if view not in observation.images]
        if missing:
            raise ValueError(f'the bc policy needs views {list(self.config.views)}; the '
                             f'observation lacks {missing} (has {sorted(observation.images)})')
        height, width = self.config.image_height, self.config.image_width
        return np.stack([resize_views(np.asarray(observation.images[view]), height, width)
                         for view in self.config.views])

    def infer(self, observation: PolicyObservation) -> np.ndarray:
        """Return the first ``execute`` actions of the predicted chunk, float64 [execute, 8]."""
        config = self.config
        images = images_to_tensor(self.observation_images(observation)[None]) \
            if config.use_images else None
        blobs = torch.from_numpy(config.blobs(observation.images,
                                              observation.calibration)[None]) \
            if config.blob_features else None
        joints = torch.from_numpy(observation.joint_position[None].astype(np.float32))
        gripper = torch.tensor([np.clip(observation.gripper_position, 0.0, 1.0)],
                               dtype=torch.float32)
        tokens = self._instruction_tokens(observation.instruction or self._instruction)
        with torch.inference_mode():
            actions = self.network(images, joints, gripper, tokens, blobs)[0]
        return actions[:self.config.execute].double().numpy()


def with_vocabulary(policy: BCPolicy, instructions: Iterable[str]) -> BCPolicy:
    """Return a copy of ``policy`` that also knows the words of ``instructions``.

    New words are appended to the vocabulary (the ids of known words stay), and their
    embeddings start as the ``<unk>`` embedding, so the copy acts exactly as ``policy``
    until it is trained (fine-tuning can then tell "left" from "right"). ``policy`` itself
    is returned when every word is known.
    """
    config = policy.config
    known = set(config.vocabulary)
    new = tuple(word for word in build_vocabulary(instructions) if word not in known)
    if not new:
        return policy
    wider = BCConfig.from_dict({**config.to_dict(),
                                'vocabulary': list(config.vocabulary + new)})
    network = BCNetwork(wider)
    state = {key: value.clone() for key, value in policy.network.state_dict().items()}
    old_rows = state['word_embedding.weight']
    rows = old_rows[UNKNOWN_TOKEN].expand(len(new), -1)
    state['word_embedding.weight'] = torch.cat([old_rows, rows], dim=0)
    network.load_state_dict(state)
    return BCPolicy(network, policy.metadata)


class BCCheckpointError(ValueError):
    """A BC checkpoint folder is not one, or does not match its configuration."""


def _network_of(policy_or_network: Union[BCPolicy, BCNetwork]) -> Tuple[BCNetwork, dict]:
    if isinstance(policy_or_network, BCPolicy):
        return policy_or_network.network, policy_or_network.metadata
    if isinstance(policy_or_network, BCNetwork):
        return policy_or_network, {}
    raise ValueError(f'expected a BCPolicy or BCNetwork, got {type(policy_or_network).__name__}')


def save_bc(policy_or_network: Union[BCPolicy, BCNetwork], folder: PathLike,
            metadata: Optional[Mapping[str, Any]] = None) -> Path:
    """Write a policy (or bare network) to ``folder`` (created if needed); return it.

    The folder holds ``config.json`` (the :class:`BCConfig`), ``model.safetensors`` (the
    state dict) and ``metadata.json`` (format, creation time, parameter count and the
    training facts: the policy's metadata updated with ``metadata``, JSON-ready).
    """
    network, training = _network_of(policy_or_network)
    training = {**training, **dict(metadata or {})}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {name: tensor.detach().cpu().contiguous()
               for name, tensor in network.state_dict().items()}
    save_file(tensors, str(folder / WEIGHTS_FILE), metadata={'format': FORMAT_NAME})
    (folder / CONFIG_FILE).write_text(json.dumps(network.config.to_dict(), indent=2) + '\n')
    info = {'format': FORMAT_NAME, 'format_version': FORMAT_VERSION,
            'created_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(),
            'parameter_count': network.parameter_count(), 'torch': torch.__version__,
            'training': training}
    (folder / METADATA_FILE).write_text(json.dumps(info, indent=2) + '\n')
    return folder


def _require(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f'{folder} is not a bc policy folder: it has no {name}')
    return path


def _check_state(folder: Path, network: BCNetwork,
                 tensors: Mapping[str, torch.Tensor]) -> None:
    expected = {name: tuple(t.shape) for name, t in network.state_dict().items()}
    found = {name: tuple(t.shape) for name, t in tensors.items()}
    problems = [f'missing {name}' for name in sorted(set(expected) - set(found))]
    problems += [f'unexpected {name}' for name in sorted(set(found) - set(expected))]
    problems += [f'{name}: {found[name]} in the weights, {expected[name]} in the config'
                 for name in sorted(set(found) & set(expected)) if found[name] != expected[name]]
    if problems:
        shown = '; '.join(problems[:5]) + (f' (+{len(problems) - 5} more)'
                                           if len(problems) > 5 else '')
        raise BCCheckpointError(f'{folder}: the weights do not match {CONFIG_FILE}: {shown}')


def load_bc(folder: PathLike) -> BCPolicy:
    """Read a policy written by :func:`save_bc` (safetensors only, nothing unpickled).

    Raises:
        FileNotFoundError: no folder, or it lacks config.json / model.safetensors.
        BCCheckpointError: another format, an invalid config, or weights that do not
            match the config.

    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f'no bc policy folder at {folder}')
    config_path = _require(folder, CONFIG_FILE)
    weights_path = _require(folder, WEIGHTS_FILE)
    try:
        config = BCConfig.from_dict(json.loads(config_path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError) as error:
        raise BCCheckpointError(f'{config_path}: not a valid BCConfig ({error})') from error
    try:
        with safe_open(str(weights_path), framework='pt') as handle:
            header = handle.metadata() or {}
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as error:
        raise BCCheckpointError(f'{weights_path}: not a safetensors file ({error})') from error
    if header.get('format') != FORMAT_NAME:
        raise BCCheckpointError(f'{weights_path}: not a bc policy (format '
                                f'{header.get("format")!r}, expected {FORMAT_NAME!r})')
    network = BCNetwork(config)
    _check_state(folder, network, tensors)
    network.load_state_dict(tensors)
    training: Dict[str, Any] = {}
    if (folder / METADATA_FILE).is_file():
        try:
            info = json.loads((folder / METADATA_FILE).read_text())
        except json.JSONDecodeError as error:
            raise BCCheckpointError(f'{folder / METADATA_FILE}: not JSON ({error})') from error
        if info.get('format_version') != FORMAT_VERSION:
            raise BCCheckpointError(f'{folder / METADATA_FILE}: format_version '
                                    f'{info.get("format_version")!r}; this code reads '
                                    f'{FORMAT_VERSION}')
        training = dict(info.get('training', {}))
    return BCPolicy(network, training)
