"""The Ctrl-World world model: multi-view latent video diffusion conditioned on frame poses.

Layout of one chunk (k = ``num_history``, H = ``num_future``, V = ``num_views``):

* every view is encoded on its own by the VAE; the V latents [C, h, w] of one time step are
  stacked along the height into one latent frame [C, V*h, w] (view 0 on top), so spatial
  attention spans all views;
* the UNet sees k clean history frames followed by H noisy future frames; the first future
  frame is the current observation, whose latent (the *condition frame*) is also
  concatenated on channels to every frame (``2 C`` input channels);
* frame ``f`` carries one pose token (its 7-D pose through :class:`PoseEncoder`), seen only
  by that frame's spatial cross-attention (:mod:`frame_attention`).

Diffusion follows the reference (EDM, v-parameterisation, sigma_data = 1): the UNet gets
``c_in * x`` for the future frames, ``c_noise = ln(sigma) / 4`` as its timestep and SVD's
added time ids ``(fps, motion_bucket_id, noise_aug_strength)``; the denoised estimate is
``c_skip * x + c_out * F``. The unconditional branch of classifier-free guidance is the
same call with all-zero tokens (:meth:`CtrlWorldModel.unconditional_tokens`); history and
condition frame stay as they are.
"""

from typing import List, Optional, Union

from diffusers import UNetSpatioTemporalConditionModel
import torch
from torch import nn

from ctrl_world_ros.model.config import get_config, WorldModelConfig
from ctrl_world_ros.model.edm import edm_preconditioning
from ctrl_world_ros.model.frame_attention import install_frame_attention
from ctrl_world_ros.model.pose_encoder import ClipTextEmbedder, PoseEncoder
from ctrl_world_ros.model.vae import build_vae, decode_latents, encode_images

COMPONENTS = ('unet', 'vae', 'action_encoder')


def _draw(kind: str, shape, generator: Optional[torch.Generator],
          like: torch.Tensor) -> torch.Tensor:
    """Draw float32 normal/uniform numbers on ``generator``'s device, moved to ``like``'s."""
    device = generator.device if generator is not None else like.device
    sampler = torch.randn if kind == 'normal' else torch.rand
    values = sampler(tuple(shape), generator=generator, device=device, dtype=torch.float32)
    return values.to(like.device)


def _bcast(values: torch.Tensor, ndim: int) -> torch.Tensor:
    """View [B] or [B, F] values as [B, (F,) 1, ...] with ``ndim`` dims."""
    return values.reshape(values.shape + (1,) * (ndim - values.ndim))


def _is_meta(tensor: torch.Tensor) -> bool:
    return tensor.device.type == 'meta'


class CtrlWorldModel(nn.Module):
    """Ctrl-World: stock SVD spatio-temporal UNet + per-view VAE + frame pose encoder.

    Submodule names match the official checkpoint: ``unet``, ``vae`` and
    ``action_encoder.action_encode.{0,2,4}``. The VAE is frozen (``requires_grad=False``)
    as in the reference; the UNet and the pose encoder are trainable.
    """

    def __init__(self, config: WorldModelConfig):
        """Build the model for ``config`` with random weights (any device context works)."""
        super().__init__()
        if not isinstance(config, WorldModelConfig):
            raise ValueError(f'config must be a WorldModelConfig, got {type(config)}')
        self.config = config
        text_dim = config.text.embedding_dim if config.text.enabled else None
        self.text_embedder = (ClipTextEmbedder(config.text.encoder_path)
                              if config.text.enabled else None)
        self.unet = UNetSpatioTemporalConditionModel(**config.unet.diffusers_kwargs())
        install_frame_attention(self.unet)
        self.vae = build_vae(config.vae)
        self.vae.requires_grad_(False)
        self.action_encoder = PoseEncoder(
            pose_dim=config.pose_dim, hidden_dim=config.pose_hidden,
            token_dim=config.frame_token_dim, pose_low=config.pose_low,
            pose_high=config.pose_high, text_dim=text_dim)

    @classmethod
    def from_config(cls, config: Union[WorldModelConfig, str]) -> 'CtrlWorldModel':
        """Build a randomly initialised model from a config or a registered config name."""
        return cls(get_config(config) if isinstance(config, str) else config)

    @property
    def device(self) -> torch.device:
        """Device of the UNet parameters."""
        return self.unet.conv_in.weight.device

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the UNet parameters."""
        return self.unet.conv_in.weight.dtype

    def parameter_count(self, component: Optional[str] = None,
                        trainable_only: bool = False) -> int:
        """Count parameters of the whole model or of ``component`` (unet/vae/action_encoder)."""
        if component is None:
            module: nn.Module = self
        elif component in COMPONENTS:
            module = getattr(self, component)
        else:
            raise ValueError(f'unknown component {component!r}; choose from {COMPONENTS}')
        return sum(p.numel() for p in module.parameters()
                   if p.requires_grad or not trainable_only)

    def enable_gradient_checkpointing(self) -> None:
        """Recompute UNet activations in the backward pass (saves memory when training)."""
        self.unet.enable_gradient_checkpointing()

    # ----------------------------------------------------------------------- VAE

    def _check_images(self, images: torch.Tensor) -> None:
        cfg = self.config
        expected = (cfg.num_views, 3, cfg.view_height, cfg.view_width)
        if not isinstance(images, torch.Tensor) or images.ndim != 5:
            shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images)
            raise ValueError(f'images must be [B, V, 3, H, W] = '
                             f'[B, {", ".join(map(str, expected))}], got {shape}')
        if images.shape[1] != cfg.num_views:
            raise ValueError(f'images have {images.shape[1]} views, the model expects '
                             f'{cfg.num_views}')
        if images.shape[2] != 3:
            raise ValueError(f'images must be RGB (3 channels) in dim 2, got {images.shape[2]}')
        if tuple(images.shape[3:]) != (cfg.view_height, cfg.view_width):
            raise ValueError(
                f'images are {images.shape[3]}x{images.shape[4]} (HxW), the model expects '
                f'{cfg.view_height}x{cfg.view_width}')

    def encode_views(self, images: torch.Tensor, generator: Optional[torch.Generator] = None,
                     sample: bool = False) -> torch.Tensor:
        """Encode multi-view RGB images [B, V, 3, H, W] to stacked latents [B, C, V*h, w].

        ``images`` are uint8 in [0, 255] or float in [0, 1]. Latents are float32, scaled by
        the VAE scaling factor; the posterior mean is used unless ``sample`` (then ``generator``
        draws the posterior sample, as the reference does).
        """
        self._check_images(images)
        if images.dtype == torch.uint8:
            pixels = images.float() / 255.0
        elif torch.is_floating_point(images):
            pixels = images.float()
            if not _is_meta(pixels):
                if not bool(torch.isfinite(pixels).all()):
                    raise ValueError('images contain NaN or Inf')
                low, high = float(pixels.min()), float(pixels.max())
                if low < -1e-3 or high > 1.0 + 1e-3:
                    raise ValueError(f'float images must be in [0, 1], got values in '
                                     f'[{low:.3g}, {high:.3g}] (pass uint8 for [0, 255])')
        else:
            raise ValueError(f'images must be uint8 or floating, got {images.dtype}')
        batch, views = images.shape[:2]
        flat = (pixels * 2.0 - 1.0).flatten(0, 1).to(self.vae.device)
        latents = encode_images(self.vae, self.config.vae, flat, generator, sample)
        latents = latents.float().reshape(batch, views, *latents.shape[1:])  # [B, V, C, h, w]
        return latents.permute(0, 2, 1, 3, 4).flatten(2, 3)  # [B, C, V*h, w]

    def _check_latents(self, name: str, latents: torch.Tensor,
                       frames: Optional[int]) -> None:
        cfg = self.config
        frame_shape = (cfg.latent_channels, cfg.stacked_latent_height, cfg.latent_width)
        if frames is None:
            ok = latents.ndim == 4 and tuple(latents.shape[1:]) == frame_shape
            expected = f'[B, {", ".join(map(str, frame_shape))}]'
        else:
            ok = latents.ndim == 5 and tuple(latents.shape[1:]) == (frames, *frame_shape)
            expected = f'[B, {frames}, {", ".join(map(str, frame_shape))}]'
        if not ok:
            raise ValueError(
                f'{name} must have shape {expected} (frames, C, V*h, w for {cfg.num_views} '
                f'views), got {tuple(latents.shape)}')

    def decode_views(self, latents: torch.Tensor,
                     clips_per_call: Optional[int] = None) -> torch.Tensor:
        """Decode stacked latents [B, F, C, V*h, w] to float images [B, F, V, 3, H, W] in [0, 1].

        Each view is decoded as one clip of F frames (the SVD temporal decoder mixes frames
        within a clip). ``clips_per_call`` bounds how many clips go through the VAE at once.
        """
        if latents.ndim != 5:
            raise ValueError(f'latents must be [B, F, C, V*h, w], got {tuple(latents.shape)}')
        self._check_latents('latents', latents, latents.shape[1])
        cfg = self.config
        batch, frames = latents.shape[:2]
        per_view = latents.reshape(batch, frames, cfg.latent_channels, cfg.num_views,
                                   cfg.latent_height, cfg.latent_width)
        clips = per_view.permute(0, 3, 1, 2, 4, 5).flatten(0, 2)  # [B*V*F, C, h, w]
        step = (clips_per_call or batch * cfg.num_views) * frames
        decoded = torch.cat([
            decode_latents(self.vae, cfg.vae, clips[start:start + step].to(self.vae.device),
                           frames)
            for start in range(0, clips.shape[0], step)])
        images = decoded.reshape(batch, cfg.num_views, frames, *decoded.shape[1:])
        images = images.permute(0, 2, 1, 3, 4, 5)  # [B, F, V, 3, H, W]
        return ((images.float() + 1.0) / 2.0).clamp(0.0, 1.0)

    # -------------------------------------------------------------- conditioning

    def encode_text(self, texts: List[str]) -> torch.Tensor:
        """Return CLIP ``text_embeds`` [B, 512] for ``texts`` (needs text enabled)."""
        if self.text_embedder is None:
            raise ValueError('text conditioning is disabled (config.text.encoder_path is None)')
        return self.text_embedder(texts, device=self.device)

    def pose_tokens(self, poses: torch.Tensor,
                    text_embedding: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Return frame tokens [B, F, D] for raw poses [B, F, 7] (xyz m, euler rad, gripper).

        ``text_embedding`` [B, 512] (CLIP ``text_embeds``) is added to every token; only
        allowed when text conditioning is enabled. Without ``frame_conditioning`` every
        frame gets the mean token of the chunk (the ablation).
        """
        tokens = self.action_encoder(poses, text_embedding)
        if not self.config.frame_conditioning:
            tokens = tokens.mean(dim=1, keepdim=True).expand_as(tokens)
        return tokens

    @staticmethod
    def unconditional_tokens(tokens: torch.Tensor) -> torch.Tensor:
        """Return the tokens of the unconditional CFG branch: all zeros, shaped like ``tokens``.

        This is what the reference trains with (condition dropout) and samples with; the
        history latents and the condition frame are the same in both branches.
        """
        return torch.zeros_like(tokens)

    def added_time_ids(self, batch: int, noise_aug_strength: Optional[float] = None,
                       device: Optional[torch.device] = None,
                       dtype: Optional[torch.dtype] = None) -> torch.Tensor:
        """Return SVD's added time ids [B, 3]: (fps, motion_bucket_id, noise_aug_strength).

        The reference trains with noise_aug_strength 0.0 (the config default); its rollout
        pipeline passes 0.02 by default, which can be given here.
        """
        cfg = self.config
        aug = cfg.noise_aug_strength if noise_aug_strength is None else float(noise_aug_strength)
        ids = torch.tensor([[float(cfg.fps), float(cfg.motion_bucket_id), aug]],
                           device=device or self.device, dtype=dtype or self.dtype)
        return ids.expand(batch, -1)

    # ------------------------------------------------------------------ denoiser

    def _sigma_vector(self, sigma: Union[float, torch.Tensor], batch: int,
                      device: torch.device) -> torch.Tensor:
        sigma = torch.as_tensor(sigma, dtype=torch.float32, device=device)
        if sigma.numel() == 1:
            sigma = sigma.reshape(1).expand(batch)
        elif sigma.numel() == batch and sigma.shape[0] == batch:
            sigma = sigma.reshape(batch)
        else:
            raise ValueError(f'sigma must be a scalar, [B] or [B, 1, ...] with B={batch}, got '
                             f'shape {tuple(sigma.shape)}')
        if not _is_meta(sigma) and not bool((torch.isfinite(sigma) & (sigma > 0)).all()):
            raise ValueError(f'sigma must be finite and > 0, got {sigma.tolist()}')
        return sigma.float()

    def _check_tokens(self, tokens: torch.Tensor, batch: int) -> None:
        expected = (batch, self.config.num_frames, self.config.frame_token_dim)
        if not isinstance(tokens, torch.Tensor) or tuple(tokens.shape) != expected:
            shape = tuple(tokens.shape) if isinstance(tokens, torch.Tensor) else type(tokens)
            raise ValueError(f'tokens must have shape [B, k+H, D] = {list(expected)}, got '
                             f'{shape}')

    def _future_velocity(self, history_in: torch.Tensor, future_in: torch.Tensor,
                         condition: torch.Tensor, c_noise: torch.Tensor, tokens: torch.Tensor,
                         noise_aug_strength: Optional[float]) -> torch.Tensor:
        """Run the UNet on [history_in, future_in] (+ condition channels); return F of the future.

        ``history_in`` [B, k, C, V*h, w] and ``future_in`` [B, H, ...] are the network inputs
        (already preconditioned), ``condition`` [B, C, V*h, w] is the scaled condition latent
        (divided by the VAE scaling factor here, as the reference does).
        """
        cfg = self.config
        dtype = self.dtype
        frames = torch.cat([history_in, future_in], dim=1)
        channels = (condition / cfg.vae.scaling_factor)[:, None].expand_as(frames)
        if cfg.history_condition_zero:
            channels = torch.cat([torch.zeros_like(channels[:, :cfg.num_history]),
                                  channels[:, cfg.num_history:]], dim=1)
        sample = torch.cat([frames, channels], dim=2).to(device=self.device, dtype=dtype)
        batch = sample.shape[0]
        out = self.unet(
            sample, c_noise.to(device=self.device, dtype=dtype),
            encoder_hidden_states=tokens.to(device=self.device, dtype=dtype),
            added_time_ids=self.added_time_ids(batch, noise_aug_strength),
            return_dict=False)[0]
        return out[:, cfg.num_history:]

    def denoise(self, noisy_future: torch.Tensor, sigma: Union[float, torch.Tensor],
                history: torch.Tensor, condition: torch.Tensor, tokens: torch.Tensor,
                noise_aug_strength: Optional[float] = None) -> torch.Tensor:
        """Return the denoised future x0 [B, H, C, V*h, w] (EDM v-parameterised denoiser).

        Args:
            noisy_future: [B, H, C, V*h, w] future latents at noise level ``sigma``.
            sigma: scalar, [B] or [B, 1, ...] noise level(s) > 0 (latent units).
            history: [B, k, C, V*h, w] clean (scaled) history latents, fed as they are.
            condition: [B, C, V*h, w] scaled latent of the current frame.
            tokens: [B, k+H, D] frame tokens (:meth:`pose_tokens`); for the unconditional
                CFG branch pass :meth:`unconditional_tokens` of them.
            noise_aug_strength: overrides the config's third added time id.

        """
        cfg = self.config
        self._check_latents('noisy_future', noisy_future, cfg.num_future)
        batch = noisy_future.shape[0]
        self._check_latents('history', history, cfg.num_history)
        self._check_latents('condition', condition, None)
        if history.shape[0] != batch or condition.shape[0] != batch:
            raise ValueError(f'batch sizes differ: noisy_future {batch}, history '
                             f'{history.shape[0]}, condition {condition.shape[0]}')
        self._check_tokens(tokens, batch)
        sigma = self._sigma_vector(sigma, batch, noisy_future.device)
        c_skip, c_out, c_in, c_noise = edm_preconditioning(sigma)
        x = noisy_future.float()
        velocity = self._future_velocity(history.float(), _bcast(c_in, x.ndim) * x,
                                         condition.float(), c_noise, tokens, noise_aug_strength)
        velocity = velocity.float().to(x.device)
        x0 = _bcast(c_skip, x.ndim) * x + _bcast(c_out, x.ndim) * velocity
        return x0.to(noisy_future.dtype)

    # ------------------------------------------------------------------ training

    def training_loss(self, latents: torch.Tensor, poses: torch.Tensor,
                      generator: Optional[torch.Generator] = None,
                      text_embedding: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Return the reference's EDM training loss (scalar) for one batch of chunks.

        Args:
            latents: [B, k+H, C, V*h, w] clean scaled latents; the condition frame is k
                (``future_includes_current``) or k - 1.
            poses: [B, k+H, 7] raw poses of the same frames.
            generator: the only source of randomness (sigma, noise, history and condition
                augmentation, condition dropout); draws happen on its device.
            text_embedding: optional [B, 512] CLIP text embeddings.

        Per sample: ``ln(sigma) ~ N(P_mean, P_std^2)``, weight ``(sigma^2+1)/sigma^2``, squared
        error of x0 on the future frames only. History frames get
        ``(x + s_h n) / sqrt(s_h^2+1)`` with ``s_h ~ N(0, history_noise_std^2)`` per frame;
        the condition frame ``c_in(s_c) (x + s_c n)`` with ``s_c ~ U(0, condition_noise_max)``;
        a ``condition_dropout`` fraction of samples get the unconditional (zero) tokens.
        """
        cfg = self.config
        k = cfg.num_history
        self._check_latents('latents', latents, cfg.num_frames)
        batch = latents.shape[0]
        if not isinstance(poses, torch.Tensor) or poses.ndim != 3 or poses.shape[:2] != (
                batch, cfg.num_frames):
            shape = tuple(poses.shape) if isinstance(poses, torch.Tensor) else type(poses)
            raise ValueError(f'poses must have shape [{batch}, {cfg.num_frames}, '
                             f'{cfg.pose_dim}], got {shape}')
        x = latents.float()
        history, future = x[:, :k], x[:, k:]

        # Condition frame (the current observation), noise-augmented.
        condition = x[:, k if cfg.future_includes_current else k - 1]
        sigma_c = _draw('uniform', (batch,), generator, x) * cfg.condition_noise_max
        sigma_c = _bcast(sigma_c, condition.ndim)
        noise_c = _draw('normal', condition.shape, generator, x)
        condition = (condition + sigma_c * noise_c) / torch.sqrt(sigma_c ** 2 + 1.0)

        # Tokens, with condition dropout to the unconditional (all-zero) tokens.
        tokens = self.pose_tokens(poses, text_embedding)
        keep = _draw('uniform', (batch,), generator, x) >= cfg.condition_dropout
        tokens = tokens * _bcast(keep.to(device=tokens.device, dtype=tokens.dtype), 3)

        # Future frames at a lognormal noise level.
        sigma = torch.exp(_draw('normal', (batch,), generator, x) * cfg.train_p_std
                          + cfg.train_p_mean)
        c_skip, c_out, c_in, c_noise = edm_preconditioning(sigma)
        noisy_future = future + _bcast(sigma, future.ndim) * _draw(
            'normal', future.shape, generator, x)

        # History frames: small per-frame noise, variance-preserving rescale.
        sigma_h = _bcast(_draw('normal', (batch, k), generator, x) * cfg.history_noise_std,
                         history.ndim)
        noise_h = _draw('normal', history.shape, generator, x)
        history_in = (history + sigma_h * noise_h) / torch.sqrt(sigma_h ** 2 + 1.0)

        velocity = self._future_velocity(history_in, _bcast(c_in, x.ndim) * noisy_future,
                                         condition, c_noise, tokens, None)
        velocity = velocity.float().to(x.device)
        x0 = _bcast(c_skip, x.ndim) * noisy_future + _bcast(c_out, x.ndim) * velocity
        weight = _bcast((sigma ** 2 + 1.0) / sigma ** 2, x.ndim)
        return ((x0 - future) ** 2 * weight).mean()
