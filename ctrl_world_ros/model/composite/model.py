"""The compositing world model: every future pixel is a copy, a moved copy, memory or generated.

Why: a small latent video model on a CPU erases the scene's small objects in its
autoencoder and re-generates every pixel of every frame, so a still scene drifts and the
imagined world dissolves within a second (``shared/WORLD_MODEL.md``). Here the world is
predicted in pixel space (three views of 96x160 stacked along the height) as a per-pixel
mixture of candidates (``CompositeConfig.candidates``):

* ``static``: the current frame as the static world looks from the future camera pose
  (fixed cameras: the current frame itself; the wrist camera: the table-plane homography
  of its flange motion);
* ``carried``: the current frame moved with the grasp point (a held or pushed object; for
  the wrist camera, which rides with the gripper, the current frame);
* ``memory``: the background memory, the latest frame in which each pixel was not behind
  the arm (retrieval by the arm's pose: FK-rendered occupancy of every remembered frame);
* ``generated``: an EDM denoiser's estimate (v-parameterised, pixel space), the part that
  is sampled: what no candidate shows, above all what the gripper does to an object;
* ``arm`` (``use_arm_warp``): the current arm moved link by link to its pose at the
  future frame (each link's image motion from FK and the calibration).

With ``inpaint_memory`` the memory is offered everywhere: pixels it never saw (behind the
arm since the first frame) hold the current frame inpainted there.

A small UNet sees the noisy target, the candidates and the arm masks (FK + the episode's
camera calibration) and outputs the candidates' logits and the generated pixels. Pixels
outside the *change gate* (where no moving link is, now or at the target) are the
``static`` candidate exactly, so a still scene is held bit for bit. Each future frame gets
its own pose token (frame-level conditioning); the views are predicted jointly (one image
of stacked views). Sampling is a few Euler steps of the EDM ODE (Karras sigmas) with the
same initial noise for every frame of a chunk.
"""

from dataclasses import dataclass, replace
import math
from typing import Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from ctrl_world_ros.model.cancellation import check_stop, StopCheck
from ctrl_world_ros.model.composite.config import CompositeConfig, get_composite_config
from ctrl_world_ros.model.composite.geometry import ChunkGeometry
from ctrl_world_ros.model.composite.images import (
    fill_unseen_links, inpaint_views, reference_static_views, remap_views, stack_masks,
    stack_views, translation, warp_views)
from ctrl_world_ros.model.composite.network import CompositeNetwork
from ctrl_world_ros.model.composite.rules import forced_candidates

_BLOCKED = -1.0e4
"""Logit of a candidate that is not offered at a pixel."""


@dataclass
class ChunkInputs:
    """The network-ready inputs of a batch of chunks (B chunks, F frames, V*H x W images).

    Images are float32 in [-1, 1]; masks float32 0/1.

    Attributes:
        current: [B, 3, VH, W] the current frame.
        static: [B, F, 3, VH, W] the static candidate per future frame.
        carried: [B, F, 3, VH, W] the carried candidate.
        memory: [B, 3, VH, W] the background memory.
        memory_valid: [B, 1, VH, W] where the memory holds a pixel it saw.
        memory_offered: [B, 1, VH, W] where the memory candidate is offered.
        arm_current: [B, 1, VH, W] the arm now.
        arm_future: [B, F, 1, VH, W] the arm at each future frame.
        change: [B, F, 1, VH, W] the change gate.
        calibrated: [B] 1.0 where the chunk had a calibration.
        features: [B, F, POSE_FEATURES] per-frame pose features.
        arm: [B, F, 3, VH, W] the arm candidate (``None`` without ``use_arm_warp``).
        arm_valid: [B, F, 1, VH, W] where it is offered (``None`` likewise).
        forced: [B, F, 1, VH, W] int64, the candidate index the geometry gives a pixel, -1
            where the network decides (``None`` without ``geometry_rules``).

    """

    current: torch.Tensor
    static: torch.Tensor
    carried: torch.Tensor
    memory: torch.Tensor
    memory_valid: torch.Tensor
    arm_current: torch.Tensor
    arm_future: torch.Tensor
    change: torch.Tensor
    calibrated: torch.Tensor
    features: torch.Tensor
    memory_offered: torch.Tensor
    arm: Optional[torch.Tensor] = None
    arm_valid: Optional[torch.Tensor] = None
    forced: Optional[torch.Tensor] = None

    @property
    def batch(self) -> int:
        """Return B."""
        return int(self.current.shape[0])

    @property
    def frames(self) -> int:
        """Return F."""
        return int(self.static.shape[1])


def _first_argmax(columns: Sequence[torch.Tensor]) -> torch.Tensor:
    """Return [N, 1, H, W] int64: the index of the largest of K columns [N, 1, H, W].

    The first on ties, as ``argmax`` over the stacked columns, without stacking them (an
    argmax across channels is slow on CPU).
    """
    best = columns[0]
    chosen = torch.zeros(best.shape, dtype=torch.int64, device=best.device)
    for k, column in enumerate(columns[1:], start=1):
        larger = column > best
        chosen = torch.where(larger, k, chosen)
        best = torch.where(larger, column, best)
    return chosen


class CompositeWorldModel(nn.Module):
    """The compositing world model (see the module docstring)."""

    def __init__(self, config: CompositeConfig) -> None:
        """Build the network for ``config`` with random weights."""
        super().__init__()
        if not isinstance(config, CompositeConfig):
            raise ValueError(f'config must be a CompositeConfig, got {type(config)}')
        self.config = config
        self.network = CompositeNetwork(config)
        self.register_buffer('pose_low', torch.tensor(config.pose_low), persistent=False)
        self.register_buffer('pose_high', torch.tensor(config.pose_high), persistent=False)

    @classmethod
    def from_config(cls, config: Union[CompositeConfig, str]) -> 'CompositeWorldModel':
        """Build a random model from a config or a registered composite config name."""
        return cls(get_composite_config(config) if isinstance(config, str) else config)

    @property
    def device(self) -> torch.device:
        """Return the parameters' device."""
        return self.network.stem.weight.device

    def parameter_count(self) -> int:
        """Return the number of parameters."""
        return sum(p.numel() for p in self.parameters())

    # -------------------------------------------------------------------- inputs

    def pose_features(self, current: np.ndarray, future: np.ndarray) -> np.ndarray:
        """Return [B, F, POSE_FEATURES] from poses [B, 7] and [B, F, 7] (xyz, euler, gripper)."""
        low = np.asarray(self.config.pose_low)
        high = np.asarray(self.config.pose_high)
        current = np.asarray(current, dtype=np.float64)
        future = np.asarray(future, dtype=np.float64)
        frames = future.shape[1]

        def scaled(pose):
            return (pose - low) / (high - low) * 2.0 - 1.0

        delta = future[..., :6] - current[:, None, :6]
        delta[..., 3:] = (delta[..., 3:] + math.pi) % (2 * math.pi) - math.pi
        offset = np.broadcast_to((np.arange(frames) + 1.0) / frames, future.shape[:2])
        features = np.concatenate([scaled(future), np.broadcast_to(
            scaled(current)[:, None], future.shape), 10.0 * delta, offset[..., None]], axis=-1)
        return features.astype(np.float32)

    def prepare(self, current: np.ndarray, geometry: Sequence[ChunkGeometry],
                memory: np.ndarray, memory_valid: np.ndarray, current_pose: np.ndarray,
                future_poses: np.ndarray,
                reference: Optional[np.ndarray] = None,
                reference_bare: Optional[np.ndarray] = None) -> ChunkInputs:
        """Return the inputs of B chunks.

        Args:
            current: [B, V, H, W, 3] uint8 current frames.
            geometry: B chunk geometries (:class:`ChunkGeometry`).
            memory: [B, V, H, W, 3] uint8 background memory.
            memory_valid: [B, V, H, W] bool where the memory holds a pixel.
            current_pose: [B, 7] current flange pose + gripper.
            future_poses: [B, F, 7] future poses.
            reference: [B, V, H, W, 3] uint8 the episodes' first frames (used with
                ``config.reference_frame`` where a geometry has ``reference_*`` fields).
            reference_bare: [B, V, H, W, 3] uint8 the same with their objects inpainted
                (:func:`~ctrl_world_ros.model.composite.relief.bare_reference`), where a
                geometry has a relief's ``reference_static_bare``; None: not used.

        """
        cfg = self.config
        current = np.asarray(current)
        expected = (cfg.num_views, cfg.view_height, cfg.view_width, 3)
        if current.ndim != 5 or tuple(current.shape[1:]) != expected or current.dtype != np.uint8:
            raise ValueError(f'current frames must be uint8 [B, {", ".join(map(str, expected))}]'
                             f', got {current.dtype} {current.shape}')
        if len(geometry) != current.shape[0]:
            raise ValueError(f'{len(geometry)} geometries for {current.shape[0]} chunks')
        statics, carrieds, arms, valid = [], [], [], np.asarray(memory_valid, bool).copy()
        arm_valids, forced = [], []
        current_pose = np.asarray(current_pose, np.float64)
        future_poses = np.asarray(future_poses, np.float64)
        memory = np.asarray(memory).copy()
        offered = valid.copy()
        for b, geo in enumerate(geometry):
            if not (geo.calibrated and cfg.use_masks):
                geometry_b = None
            else:
                geometry_b = geo
            frames = geo.change.shape[0]
            if geometry_b is None:
                statics.append(np.broadcast_to(current[b], (frames,) + current.shape[1:]))
                carrieds.append(statics[-1])
                memory[b] = current[b]
                valid[b] = False
                offered[b] = False
                arms.append(statics[-1])
                arm_valids.append(np.zeros_like(geo.arm_valid))
                forced.append(np.full(geo.change.shape, -1, np.int8))
                continue
            first = (reference[b] if cfg.reference_frame and reference is not None
                     and geo.reference_source is not None else None)
            statics.append(np.stack([warp_views(current[b], geo.homography[f])
                                     for f in range(frames)]))
            carrieds.append(np.stack([warp_views(current[b], translation(geo.shift[f]))
                                      for f in range(frames)]))
            arm_valids.append(geo.arm_valid)
            if cfg.use_arm_warp:
                arms.append(np.stack([remap_views(current[b], geo.arm_source[f], geo.arm_valid[f])
                                      for f in range(frames)]))
            if first is not None:
                bare = None if reference_bare is None else reference_bare[b]
                self._from_reference(first, bare, geo, statics[-1],
                                     arms[-1] if cfg.use_arm_warp else None)
                arm_valids[-1] = np.maximum(geo.arm_valid, geo.reference_valid)
                if cfg.use_arm_warp and cfg.fill_unseen_links:
                    arm_valids[-1] = fill_unseen_links(first, geo, arms[-1], arm_valids[-1])
            if cfg.inpaint_memory:
                memory[b] = np.where(valid[b][..., None], memory[b], current[b])
                memory[b] = inpaint_views(memory[b], valid[b])
                offered[b] = True
            if cfg.geometry_rules:
                forced.append(forced_candidates(
                    geo, arm_valids[-1], offered[b] & cfg.use_memory, cfg.candidates,
                    cfg.change_dilation,
                    current_pose[b, 6], future_poses[b, :, 6], cfg.use_carried,
                    geo.hand_link))

        def tensor(array):
            return torch.from_numpy(np.ascontiguousarray(array)).to(self.device)

        def masks(name):
            return np.stack([getattr(g, name) if (g.calibrated and cfg.use_masks)
                             else np.zeros_like(getattr(g, name)) for g in geometry])

        change = np.stack([g.change if (g.calibrated and cfg.use_masks)
                           else np.ones_like(g.change) for g in geometry])
        calibrated = np.array([float(g.calibrated and cfg.use_masks) for g in geometry],
                              np.float32)
        return ChunkInputs(
            current=tensor(stack_views(current)),
            static=tensor(stack_views(np.stack(statics))),
            carried=tensor(stack_views(np.stack(carrieds))),
            memory=tensor(stack_views(memory)),
            memory_valid=tensor(stack_masks(valid)),
            arm_current=tensor(stack_masks(masks('arm_current'))),
            arm_future=tensor(stack_masks(masks('arm_future'))),
            change=tensor(stack_masks(change)),
            calibrated=tensor(calibrated),
            features=tensor(self.pose_features(current_pose, future_poses)),
            memory_offered=tensor(stack_masks(offered)),
            arm=tensor(stack_views(np.stack(arms))) if cfg.use_arm_warp else None,
            arm_valid=tensor(stack_masks(np.stack(arm_valids))) if cfg.use_arm_warp else None,
            forced=(tensor(stack_masks(np.stack(forced))).long() if cfg.geometry_rules
                    else None))

    @staticmethod
    def _from_reference(first: np.ndarray, bare: Optional[np.ndarray], geo: ChunkGeometry,
                        statics: np.ndarray, arms: Optional[np.ndarray]) -> None:
        """Overwrite candidates [F, V, H, W, 3] in place with the reference frame's pixels.

        ``first`` [V, H, W, 3] is the reference frame (``bare``: with its objects
        inpainted, or None): the arm candidate takes it where ``reference_valid``, a
        flange camera's static candidate where ``reference_static_valid``
        (:func:`~ctrl_world_ros.model.composite.images.reference_static_views`).
        """
        for f in range(statics.shape[0]):
            seen = geo.reference_static_valid[f] > 0.5
            if seen.any():
                warped = reference_static_views(first, bare, geo, f)
                np.copyto(statics[f], warped, where=seen[..., None])
            if arms is not None:
                np.copyto(arms[f], remap_views(first, geo.reference_source[f],
                                               geo.reference_valid[f]),
                          where=geo.reference_valid[f][..., None] > 0.5)

    # ------------------------------------------------------------------ denoiser

    def _preconditioning(self, sigma: torch.Tensor):
        sd = self.config.sigma_data
        c_skip = sd ** 2 / (sigma ** 2 + sd ** 2)
        c_out = sigma * sd / torch.sqrt(sigma ** 2 + sd ** 2)
        c_in = 1.0 / torch.sqrt(sigma ** 2 + sd ** 2)
        return c_skip, c_out, c_in, torch.log(sigma) / 4.0

    def _per_frame(self, tensor: torch.Tensor) -> torch.Tensor:
        """[B, F, ...] -> [B*F, ...]."""
        return tensor.reshape((-1,) + tensor.shape[2:])

    def _repeat(self, tensor: torch.Tensor, frames: int) -> torch.Tensor:
        """[B, ...] -> [B*F, ...], each chunk's tensor for each of its F frames."""
        return tensor[:, None].expand((tensor.shape[0], frames) + tensor.shape[1:]).reshape(
            (-1,) + tensor.shape[1:])

    def condition(self, inputs: ChunkInputs):
        """Return the network's share of the inputs that are fixed while a chunk is denoised."""
        cfg = self.config
        b, f = inputs.batch, inputs.frames
        calibrated = inputs.calibrated[:, None, None, None].expand(
            b, 1, cfg.stacked_height, cfg.view_width)
        parts = [self._per_frame(inputs.static), self._per_frame(inputs.carried),
                 self._repeat(inputs.memory, f), self._repeat(inputs.arm_current, f),
                 self._per_frame(inputs.arm_future), self._per_frame(inputs.change),
                 self._repeat(inputs.memory_valid, f), self._repeat(calibrated, f)]
        if cfg.use_arm_warp:
            parts += [self._per_frame(inputs.arm), self._per_frame(inputs.arm_valid)]
        return self.network.condition(torch.cat(parts, dim=1))

    def denoise(self, noisy: torch.Tensor, sigma: torch.Tensor, inputs: ChunkInputs,
                return_weights: bool = False, conditioned=None, hard: bool = False,
                generated_offset: float = 0.0):
        """Return the denoised future frames x0 [B, F, 3, VH, W] of ``noisy`` at ``sigma``.

        Args:
            noisy: [B, F, 3, VH, W] noisy future frames (pixels in [-1, 1] + noise).
            sigma: [B] noise levels > 0.
            inputs: the chunks' inputs (:meth:`prepare`).
            return_weights: also return the candidate weights [B, F, K, VH, W]
                (``config.candidates`` order).
            conditioned: :meth:`condition` of ``inputs`` when already computed.
            hard: each pixel takes its most likely candidate alone (no blend of two
                candidates' pixels; for sampling).
            generated_offset: added to the generated candidate's logit (for sampling:
                below 0 a pixel takes a shown candidate unless the network prefers
                generating it by more than the offset).

        """
        cfg = self.config
        b, f = noisy.shape[:2]
        sig = sigma.to(noisy.dtype).reshape(b, 1).expand(b, f).reshape(-1)
        c_skip, c_out, c_in, c_noise = (c.reshape(-1, 1, 1, 1)
                                        for c in self._preconditioning(sig))
        flat = noisy.reshape((b * f,) + noisy.shape[2:])
        if conditioned is None:
            conditioned = self.condition(inputs)
        out = self.network(c_in * flat, conditioned, self._per_frame(inputs.features),
                           c_noise.reshape(-1))
        count = len(cfg.candidates)
        logits, velocity = out[:, :count], out[:, count:]
        generated = c_skip * flat + c_out * velocity
        blocked = torch.full_like(logits[:, :1], _BLOCKED)
        carried_logit = logits[:, 1:2] if cfg.use_carried else blocked
        offered = self._repeat(inputs.memory_offered, f)
        memory_logit = (torch.where(offered > 0.5, logits[:, 2:3], blocked) if cfg.use_memory
                        else blocked)
        static = self._per_frame(inputs.static)
        columns = [logits[:, :1], carried_logit, memory_logit,
                   logits[:, 3:4] + generated_offset]
        sources = [static, self._per_frame(inputs.carried), self._repeat(inputs.memory, f),
                   generated]
        if cfg.use_arm_warp:
            arm_valid = self._per_frame(inputs.arm_valid)
            columns.append(torch.where(arm_valid > 0.5, logits[:, 4:5], blocked))
            sources.append(self._per_frame(inputs.arm))
        forced = None if inputs.forced is None else self._per_frame(inputs.forced)
        if hard:  # each pixel its forced or most likely candidate: selected, not blended
            chosen = _first_argmax(columns)  # [B*F, 1, VH, W]
            if forced is not None:
                chosen = torch.where(forced >= 0, forced, chosen)
            mixed = sources[0]
            for k in range(1, len(sources)):
                mixed = torch.where(chosen == k, sources[k], mixed)
            weights = (chosen == torch.arange(len(sources)).reshape(1, -1, 1, 1)).to(
                flat.dtype)
        else:
            weights = torch.softmax(torch.cat(columns, dim=1), dim=1)
            if forced is not None:
                chosen = torch.nn.functional.one_hot(forced.clamp(min=0)[:, 0], len(sources))
                weights = torch.where(forced >= 0, chosen.movedim(-1, 1).to(weights.dtype),
                                      weights)
            mixed = sum(weights[:, k:k + 1] * source for k, source in enumerate(sources))
        change = self._per_frame(inputs.change)
        x0 = torch.where(change > 0.5, mixed, static).reshape(noisy.shape)
        if return_weights:
            return x0, weights.reshape((b, f) + weights.shape[1:])
        return x0

    # ------------------------------------------------------------------ training

    def training_loss(self, inputs: ChunkInputs, target: torch.Tensor,
                      generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """Return the EDM loss (scalar) on the change region of target frames [B, F, 3, VH, W].

        ``ln(sigma) ~ N(train_p_mean, train_p_std^2)`` per chunk; the squared error of the
        composite x0 (the network's mixture everywhere: the geometry rules are for
        sampling) inside the change gate, weighted by ``(s^2 + sd^2) / (s sd)^2``
        (capped at 25 so the smallest noise levels do not dominate), averaged over the
        gate's pixels.
        """
        cfg = self.config
        b = target.shape[0]
        device = target.device
        gen_device = generator.device if generator is not None else device
        sigma = torch.exp(torch.randn(b, generator=generator, device=gen_device).to(device)
                          * cfg.train_p_std + cfg.train_p_mean)
        noise = torch.randn(target.shape, generator=generator, device=gen_device).to(device)
        noisy = target + sigma.reshape(b, 1, 1, 1, 1) * noise
        x0 = self.denoise(noisy, sigma, replace(inputs, forced=None))  # rules: sampling only
        sd = cfg.sigma_data
        weight = ((sigma ** 2 + sd ** 2) / (sigma * sd) ** 2).clamp(max=25.0)
        gate = inputs.change
        error = ((x0 - target) ** 2 * gate).sum(dim=(1, 2, 3, 4))
        count = gate.sum() * 3.0 + 1.0
        return (error * weight).sum() / count

    # ------------------------------------------------------------------ sampling

    def sigmas(self, steps: int) -> torch.Tensor:
        """Return the Karras noise levels [steps + 1] (rho 7) from sigma_max down to 0."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f'steps must be a positive int, got {steps!r}')
        cfg = self.config
        if steps == 1:
            values = [cfg.sigma_max]
        else:
            ramp = np.linspace(0.0, 1.0, steps)
            rho = 7.0
            values = (cfg.sigma_max ** (1 / rho) + ramp * (
                cfg.sigma_min ** (1 / rho) - cfg.sigma_max ** (1 / rho))) ** rho
        return torch.tensor(list(values) + [0.0], dtype=torch.float32)

    @torch.no_grad()
    def sample(self, inputs: ChunkInputs, steps: int, generator: torch.Generator,
               should_stop: StopCheck = None, hard: bool = False,
               return_generated: bool = False):
        """Sample the future frames [B, F, 3, VH, W] in [-1, 1] with Euler steps.

        The initial noise is drawn once per chunk on ``generator`` and shared by its frames;
        ``should_stop`` is polled before every step (:class:`PredictionCancelled`); with
        ``hard`` the last step gives each pixel its most likely candidate alone. With
        ``return_generated`` also the generated candidate's weight [B, F, 1, VH, W] at the
        last step (0 outside the change gate).
        """
        cfg = self.config
        shape = (inputs.batch, 1, 3, cfg.stacked_height, cfg.view_width)
        noise = torch.randn(shape, generator=generator, device=generator.device)
        generated_index = self.config.candidates.index('generated')
        if not bool((inputs.change > 0.5).any()):
            check_stop(should_stop)
            held = inputs.static.clone()  # nothing may change: the network is not needed
            return (held, torch.zeros_like(inputs.change)) if return_generated else held
        sigmas = self.sigmas(steps)
        x = (noise.to(self.device) * sigmas[0]).expand(
            inputs.batch, inputs.frames, *shape[2:]).contiguous()
        x0 = x
        conditioned = self.condition(inputs)
        for i in range(steps):
            check_stop(should_stop)
            sigma = torch.full((inputs.batch,), float(sigmas[i]), device=self.device)
            x0, weights = self.denoise(x, sigma, inputs, return_weights=True,
                                       conditioned=conditioned, hard=hard and i == steps - 1,
                                       generated_offset=cfg.generated_logit_offset)
            if float(sigmas[i + 1]) > 0.0:
                x = x0 + (sigmas[i + 1] / sigmas[i]) * (x - x0)
        frames = torch.where(inputs.change > 0.5, x0.clamp(-1.0, 1.0), inputs.static)
        if not return_generated:
            return frames
        generated = weights[:, :, generated_index:generated_index + 1] * (inputs.change > 0.5)
        return frames, generated
