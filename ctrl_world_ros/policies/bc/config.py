"""The configuration of a BC network and its instruction tokens.

:class:`BCConfig` is the architecture and input layout of a
:class:`~ctrl_world_ros.policies.bc.network.BCNetwork` (validated, JSON round trip); it
also turns an instruction into token ids (a bag of words: lower-case words looked up in
``vocabulary``, unknown words map to ``<unk>``) and a view set into blob features.
:func:`build_vocabulary` collects the words of the training instructions.
"""

from dataclasses import asdict, dataclass
import re
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.policies.blob_features import (blob_features, check_colors,
                                                   FEATURE_COLORS, feature_count)
from ctrl_world_ros.robot.validation import check_int

VIEWS = ('exterior_1', 'exterior_2', 'wrist')
"""The views a DROID observation may hold (``PolicyObservation.images`` keys)."""

PAD_TOKEN = 0
"""Token id of an empty word slot (ignored by the mean)."""

UNKNOWN_TOKEN = 1
"""Token id of a word outside the vocabulary (``<unk>``)."""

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
