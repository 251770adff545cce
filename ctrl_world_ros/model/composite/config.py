"""Configuration of the compositing world model (typed, validated, JSON round-trip)."""

from dataclasses import asdict, dataclass, fields, replace
import math
import types
from typing import Any, Callable, Mapping, Tuple

from ctrl_world_ros.model.config import registered

KIND = 'composite'
"""``kind`` field of a compositing model's config.json (the latent models have none)."""

CANDIDATES = ('static', 'carried', 'memory', 'generated')
"""The per-pixel candidates every compositing model has, in logit order."""
ARM_CANDIDATE = 'arm'
"""The fifth candidate (``use_arm_warp``): the current arm moved link by link."""
_LEGACY = types.MappingProxyType({
    'use_arm_warp': False, 'inpaint_memory': False, 'grasp_memory': False,
    'hard_mixture': False, 'reference_frame': False, 'generated_logit_offset': 0.0,
    'remember_generated': True, 'fill_unseen_links': False, 'geometry_rules': False,
    'held_object': False, 'grasp_fit': False, 'wrist_relief': False})
"""Values of fields added later, for config.json files written before them."""


def _fail(field: str, value: Any, expected: str) -> None:
    raise ValueError(f'CompositeConfig.{field} must be {expected}, got {value!r}')


@dataclass(frozen=True)
class CompositeConfig:
    """Everything that fixes a compositing world model's architecture and its behaviour.

    Attributes:
        name: registry name.
        num_views: views stacked along the height (exterior_1, exterior_2, wrist).
        view_height: height of one view, pixels.
        view_width: width of one view, pixels.
        num_future: frames predicted per chunk (5 Hz: 5 frames = 15 control steps).
        steps_per_frame: control steps between frames (3 at 15 Hz).
        stem_factor: pixel-unshuffle factor of the stem (the coarse grid is HxW / f).
        widths: channels of the three UNet levels.
        head_channels: full-resolution feature channels of the compositing head.
        token_dim: width of the per-frame conditioning vector (pose token + noise level).
        attention_heads: heads of the self-attention at the coarsest level.
        sigma_data: EDM data standard deviation (pixels in [-1, 1]).
        train_p_mean: mean of ln(sigma) in training (high: the candidates are chosen
            at the first, noisiest sampling step, where the noisy target tells little).
        train_p_std: std of ln(sigma) in training.
        sigma_min: smallest sampling noise level.
        sigma_max: largest sampling noise level.
        change_dilation: pixels added around the region that may change.
        motion_tolerance: link motion (m, at 10 cm from its origin) below which a link is
            taken as still.
        use_memory: offer the memory candidate (pose-conditioned background memory).
        use_carried: offer the moved-with-the-gripper candidate.
        use_masks: render the arm from FK and calibration (masks, change gate, warps);
            False runs as if no episode had a calibration (the ablation).
        use_arm_warp: offer the ``arm`` candidate: each moving link's pixels taken from
            where that link is in the current frame (per-link affine image motion).
        inpaint_memory: where the background memory has never seen a pixel (behind the
            arm since the first frame), offer the current frame inpainted there (OpenCV
            Telea) instead of nothing.
        grasp_memory: in imagination the memory under the grasp point follows the
            gripper: forgotten when it closes (the object may leave with the hand), taken
            from the release frame when it opens (what it lets go stays there).
        hard_mixture: at sampling each pixel takes its most likely candidate alone (no
            blend of two candidates' pixels); training always blends.
        reference_frame: the ``arm`` candidate takes each arm pixel from the episode's
            first (real) frame where that frame shows the link (the current frame
            elsewhere), and a camera on the flange its ``static`` candidate from the first
            frame where the table-plane homography lands in it: in imagination the
            current frame is imagined and its errors would be copied on (sampling only:
            training takes the current frame, which is real there).
        generated_logit_offset: added to the generated candidate's logit at sampling
            (training never); below 0 favours the candidates that show real pixels.
        fill_unseen_links: with ``reference_frame``, the arm candidate's pixels that
            neither frame shows (a link hidden or outside the view in both) take the
            median colour of that link in the reference frame, where it shows it.
        remember_generated: in imagination, the background memory takes the pixels of
            a published frame that came mostly from the generated candidate too (False:
            those keep what the memory held, so generated texture is not offered back
            as remembered background in later chunks).
        geometry_rules: where the robot's geometry decides a fixed camera's pixel it takes
            that candidate alone (:mod:`~ctrl_world_ros.model.composite.rules`: the arm's
            pixels the arm candidate, the pixels the arm leaves the memory, the carry
            region while the gripper is closed the carried candidate; sampling only:
            training fits the network's own mixture everywhere); the network decides
            the rest.
        held_object: in imagination the object the gripper closes on is a layer of its
            own (:mod:`~ctrl_world_ros.model.composite.held_object`: found in the
            background memory at the grasp point, drawn moved with it into every published
            frame while held, written into the memory where it is let go; replaces
            ``grasp_memory``; sampling only).
        grasp_fit: with ``held_object``, a grasp holds only what fits between the open
            fingers (a finger coming down on an object holds nothing, the wrist camera
            sees it stay, the policy's check sees the miss), and what is held is carried
            centred between them (:func:`~ctrl_world_ros.model.composite.held_object.
            find_held_object` with the flange pose; sampling only). On in the shipped
            model since session 19, with ``wrist_relief``: without it the imagined wrist
            view sent the picker's hand 1-2 cm beside the block, so the fit judged grasps
            missed that held on the robot (``docs/results.md``).
        wrist_relief: with ``reference_frame``, a camera on the flange sees the first
            frame's objects where they stand, not flattened onto the table
            (:mod:`~ctrl_world_ros.model.composite.relief`: each object's pixels of the
            first frame get a height from the two fixed views, and a moved camera's pixel
            shows the first surface down its ray; sampling only).
        pose_low: lower bound of the pose normalisation (xyz m, euler rad, gripper).
        pose_high: upper bound of the pose normalisation.

    """

    name: str = 'default'
    num_views: int = 3
    view_height: int = 96
    view_width: int = 160
    num_future: int = 5
    steps_per_frame: int = 3
    stem_factor: int = 8
    widths: Tuple[int, int, int] = (32, 64, 128)
    head_channels: int = 8
    token_dim: int = 128
    attention_heads: int = 4
    sigma_data: float = 0.5
    train_p_mean: float = 1.0
    train_p_std: float = 1.0
    sigma_min: float = 0.02
    sigma_max: float = 5.0
    change_dilation: int = 2
    motion_tolerance: float = 5e-4
    use_memory: bool = True
    use_carried: bool = True
    use_masks: bool = True
    use_arm_warp: bool = True
    inpaint_memory: bool = True
    grasp_memory: bool = True
    hard_mixture: bool = True
    reference_frame: bool = True
    generated_logit_offset: float = -5.0
    remember_generated: bool = True
    fill_unseen_links: bool = False
    geometry_rules: bool = True
    held_object: bool = True
    grasp_fit: bool = True
    wrist_relief: bool = True
    pose_low: Tuple[float, ...] = (0.2, -0.6, -0.05, -math.pi, -math.pi, -math.pi, 0.0)
    pose_high: Tuple[float, ...] = (0.9, 0.6, 0.8, math.pi, math.pi, math.pi, 1.0)

    def __post_init__(self) -> None:
        """Validate every field (errors quote the bad value)."""
        if not isinstance(self.name, str) or not self.name:
            _fail('name', self.name, 'a non-empty string')
        for name in ('num_views', 'view_height', 'view_width', 'num_future', 'steps_per_frame',
                     'stem_factor', 'head_channels', 'token_dim', 'attention_heads'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                _fail(name, value, 'a positive int')
        object.__setattr__(self, 'widths', tuple(self.widths))
        object.__setattr__(self, 'pose_low', tuple(float(v) for v in self.pose_low))
        object.__setattr__(self, 'pose_high', tuple(float(v) for v in self.pose_high))
        if len(self.widths) != 3 or not all(isinstance(w, int) and w >= 8 and w % 4 == 0
                                            for w in self.widths):
            _fail('widths', self.widths, 'three ints >= 8, multiples of 4')
        if self.widths[2] % self.attention_heads:
            _fail('attention_heads', self.attention_heads, f'a divisor of {self.widths[2]}')
        grid = self.stem_factor * 4
        if self.view_height % grid or self.view_width % grid:
            _fail('stem_factor', self.stem_factor,
                  f'such that 4 x stem_factor divides the view size '
                  f'{self.view_height}x{self.view_width}')
        for name in ('sigma_data', 'sigma_min', 'sigma_max', 'train_p_std', 'motion_tolerance'):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                _fail(name, value, 'a finite number > 0')
        offset = self.generated_logit_offset
        if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not (
                math.isfinite(offset) and -20.0 <= offset <= 20.0):
            _fail('generated_logit_offset', offset, 'a number in [-20, 20]')
        object.__setattr__(self, 'generated_logit_offset', float(offset))
        if self.sigma_min >= self.sigma_max:
            _fail('sigma_min', self.sigma_min, f'below sigma_max {self.sigma_max}')
        if isinstance(self.change_dilation, bool) or not isinstance(
                self.change_dilation, int) or not 0 <= self.change_dilation <= 16:
            _fail('change_dilation', self.change_dilation, 'an int in [0, 16]')
        for name in ('use_memory', 'use_carried', 'use_masks', 'use_arm_warp',
                     'inpaint_memory', 'grasp_memory', 'hard_mixture', 'reference_frame',
                     'remember_generated', 'fill_unseen_links', 'geometry_rules',
                     'held_object', 'grasp_fit', 'wrist_relief'):
            if not isinstance(getattr(self, name), bool):
                _fail(name, getattr(self, name), 'a bool')
        if len(self.pose_low) != 7 or len(self.pose_high) != 7 or not all(
                lo < hi for lo, hi in zip(self.pose_low, self.pose_high)):
            _fail('pose_low', self.pose_low, '7 numbers, each below pose_high')

    @property
    def stacked_height(self) -> int:
        """Return the height of the stacked views, pixels."""
        return self.num_views * self.view_height

    @property
    def candidates(self) -> Tuple[str, ...]:
        """Return the candidates of this model, in logit order."""
        return CANDIDATES + ((ARM_CANDIDATE,) if self.use_arm_warp else ())

    @property
    def chunk_steps(self) -> int:
        """Return the control steps one chunk covers."""
        return self.num_future * self.steps_per_frame

    def to_dict(self) -> dict:
        """Return a JSON-ready dict with ``kind`` (inverse of :meth:`from_dict`)."""
        data = asdict(self)
        data['kind'] = KIND
        return {key: list(value) if isinstance(value, tuple) else value
                for key, value in data.items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'CompositeConfig':
        """Build a config from :meth:`to_dict` output; unknown keys raise ValueError.

        Fields added after a file was written take their earlier behaviour (``_LEGACY``).
        """
        data = {**_LEGACY, **dict(data)}
        if data.pop('kind', KIND) != KIND:
            raise ValueError(f'not a {KIND} model config: kind {data.get("kind")!r}')
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f'unknown CompositeConfig keys {unknown}')
        return cls(**data)


def _tiny() -> CompositeConfig:
    """Return the test size: 3 views of 32x64, narrow widths."""
    return CompositeConfig(name='composite_tiny', view_height=32, view_width=64,
                           widths=(8, 16, 16), head_channels=4, token_dim=16,
                           attention_heads=2)


def _ablation(name: str, **changes: Any) -> Callable[[], CompositeConfig]:
    def build() -> CompositeConfig:
        return replace(CompositeConfig(), name=name, **changes)
    build.__doc__ = f'Return the {name} ablation of the default: {changes}.'
    return build


_REGISTRY: Mapping[str, Callable[[], CompositeConfig]] = types.MappingProxyType({
    'default': CompositeConfig,
    'composite_tiny': _tiny,
    'default_no_memory_candidate': _ablation('default_no_memory_candidate', use_memory=False),
    'default_no_carried': _ablation('default_no_carried', use_carried=False),
    'default_no_arm_masks': _ablation('default_no_arm_masks', use_masks=False),
    'default_no_arm_warp': _ablation('default_no_arm_warp', use_arm_warp=False),
    'default_no_inpainting': _ablation('default_no_inpainting', inpaint_memory=False),
    'default_no_grasp_memory': _ablation('default_no_grasp_memory', grasp_memory=False),
    'default_soft_mixture': _ablation('default_soft_mixture', hard_mixture=False),
    'default_no_reference_frame': _ablation('default_no_reference_frame',
                                            reference_frame=False),
    'default_no_generated_offset': _ablation('default_no_generated_offset',
                                             generated_logit_offset=0.0),
    'default_no_geometry_rules': _ablation('default_no_geometry_rules', geometry_rules=False),
    'default_no_held_object': _ablation('default_no_held_object', held_object=False),
})


def composite_config_names() -> Tuple[str, ...]:
    """Names accepted by :func:`get_composite_config`."""
    return tuple(_REGISTRY)


def get_composite_config(name: str) -> CompositeConfig:
    """Return the registered config ``name``; an unknown name raises ValueError with a hint."""
    return registered(_REGISTRY, name, 'composite config')
