"""Prediction quality of a world model: the paper's open-loop rollout protocol.

From each held-out episode, the model sees the first frame and then imagines ``chunks``
auto-regressive chunks (1 s each: 5 new frames at 5 Hz) conditioned on the episode's
recorded poses, with history frames chosen from its own memory exactly as the
imagination engine does (stride or pose retrieval). The predicted frames are compared
with the recorded ones per view (:mod:`ctrl_world_ros.evaluation.metrics`).

Reference rows measured the same way: ``copy_last`` (the observed first frame repeated,
what a model that predicts no motion scores) and ``vae_reconstruction`` (ground truth
through the autoencoder: no latent world model beats its own VAE). A compositing model
(pixel space, no autoencoder) runs through the imagination engine along the episode's
recorded joints (:func:`imagine_composite`), with the episode's rig calibration.
"""

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from ctrl_world_ros.data.episode_frames import read_episode
from ctrl_world_ros.evaluation.metrics import clip_metrics, moving_mask, segment_psnr_moving
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.sampler import SamplerConfig
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.adapters import load_adapter
from ctrl_world_ros.robot.camera import RigCalibration
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.engine import ImaginationConfig, ImaginationEngine
from ctrl_world_ros.rollout.history import HistoryConfig, select_history
from ctrl_world_ros.rollout.initial_observation import InitialObservation
from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry
from ctrl_world_ros.rollout.predictor import predict_future_latents

VIEW_NAMES = ('exterior_1', 'exterior_2', 'wrist')
METRICS = ('psnr', 'ssim', 'psnr_moving', 'ssim_moving')
UNAVAILABLE = {
    'lpips': 'needs the LPIPS (AlexNet/VGG) feature weights, which cannot be downloaded here',
    'fid': 'needs the Inception-v3 feature weights, which cannot be downloaded here',
    'fvd': 'needs the I3D feature weights, which cannot be downloaded here',
}
"""Metrics that need pretrained feature extractors: reported as unavailable, never faked."""


@dataclass(frozen=True)
class Clip:
    """One evaluation clip at the model's view size.

    Attributes:
        images: [T + 1, V, H, W, 3] uint8 recorded frames; frame 0 is the observed one.
        poses: [T + 1, 7] recorded poses (xyz m, euler rad, gripper).
        source: the episode it came from.
        joints: [T + 1, 7] recorded arm joints (rad), or None when the source has none.
        calibration: the episode's rig calibration at the clip's size, or None.

    """

    images: np.ndarray
    poses: np.ndarray
    source: str
    joints: Optional[np.ndarray] = None
    calibration: Optional[RigCalibration] = None


def new_frames_per_chunk(model) -> int:
    """Return the frames a chunk adds (the future minus the current frame if included)."""
    config = model.config
    return config.num_future - int(getattr(config, 'future_includes_current', False))


def load_clips(paths: Sequence, height: int, width: int, frames: int,
               split: Optional[str] = None) -> Tuple[List[Clip], List[str]]:
    """Read the first ``frames + 1`` frames of each episode; return (clips, too-short ones).

    With ``split``, episodes of another split ('train' / 'val') are left out.
    """
    clips, skipped = [], []
    for path in paths:
        episode = read_episode(path, height, width)
        if split is not None and episode.split != split:
            continue
        if episode.num_frames < frames + 1:
            skipped.append(str(path))
            continue
        joints = episode.joints[:frames + 1] if episode.joints is not None else None
        calibration = (episode.calibration.resized(width, height)
                       if episode.calibration is not None else None)
        clips.append(Clip(episode.images[:frames + 1], episode.poses[:frames + 1],
                          episode.source, joints, calibration))
    return clips, skipped


def _to_float(images: np.ndarray) -> torch.Tensor:
    """[..., H, W, 3] uint8 -> [..., 3, H, W] float in [0, 1]."""
    tensor = torch.from_numpy(np.ascontiguousarray(images)).float() / 255.0
    return tensor.movedim(-1, -3)


def _to_uint8(images: torch.Tensor) -> np.ndarray:
    """[..., 3, H, W] float in [0, 1] -> [..., H, W, 3] uint8."""
    return (images.clamp(0, 1) * 255.0).round().byte().movedim(-3, -1).cpu().numpy()


def imagine(model: CtrlWorldModel, clips: Sequence[Clip], chunks: int, history: HistoryConfig,
            sampler: SamplerConfig, seed: int = 0, batch_size: int = 4,
            progress: bool = True) -> np.ndarray:
    """Roll the model out open-loop over each clip; return frames [N, T, V, H, W, 3] uint8.

    T = ``chunks * new_frames_per_chunk(model)``; frame t of the result predicts recorded
    frame t + 1 of the clip.
    """
    step = new_frames_per_chunk(model)
    first_new = 1 if model.config.future_includes_current else 0
    views = model.config.num_views
    generator = torch.Generator(device=model.device).manual_seed(seed)
    results = []
    bar = tqdm(total=len(clips) * chunks, desc='imagine', unit='chunk', disable=not progress)
    for start in range(0, len(clips), batch_size):
        batch = clips[start:start + batch_size]
        observed = np.stack([clip.images[0, :views] for clip in batch])
        with torch.no_grad():
            first = model.encode_views(
                torch.from_numpy(observed).permute(0, 1, 4, 2, 3).to(model.device))
        memories = []
        for index, clip in enumerate(batch):
            memory = FrameMemory(capacity=1 + chunks * step)
            memory.append(MemoryEntry(latent=first[index].float().cpu(), pose=clip.poses[0],
                                      step=0))
            memories.append(memory)
        predicted = []
        for chunk in range(chunks):
            current = chunk * step
            future = np.arange(model.config.num_future) + current + 1 - first_new
            chosen = [select_history(memory, history, clip.poses[future])
                      for memory, clip in zip(memories, batch)]
            latents = predict_future_latents(
                model, sampler,
                history=torch.stack([torch.stack([e.latent for e in entries])
                                     for entries in chosen]).to(model.device),
                condition=torch.stack([m.latest.latent for m in memories]).to(model.device),
                poses=torch.from_numpy(np.stack([np.concatenate(
                    [np.stack([e.pose for e in entries]), clip.poses[future]])
                    for entries, clip in zip(chosen, batch)])).float(),
                generator=generator)[:, first_new:].float().cpu()
            for memory, clip, clip_latents in zip(memories, batch, latents):
                for offset in range(step):
                    frame = current + 1 + offset
                    memory.append(MemoryEntry(latent=clip_latents[offset],
                                              pose=clip.poses[frame], step=3 * frame))
            predicted.append(latents)
            bar.update(len(batch))
        with torch.no_grad():
            decoded = model.decode_views(torch.cat(predicted, dim=1).to(model.device))
        results.append(_to_uint8(decoded))
    bar.close()
    return np.concatenate(results)


def imagine_composite(model: CompositeWorldModel, clips: Sequence[Clip], chunks: int,
                      steps: int = 1, seed: int = 0, calibrated: bool = True,
                      progress: bool = True) -> np.ndarray:
    """Roll a compositing model out along each clip's recorded joints [N, T, V, H, W, 3].

    Each chunk's 15 control steps follow the recorded joints of its 5 frames (linear in
    between, which the model does not see); frame t of the result predicts recorded frame
    t + 1. ``calibrated=False`` drops the clips' calibration (the masks-absent mode).
    """
    frames_per_chunk = model.config.num_future
    spf = model.config.steps_per_frame
    engine = ImaginationEngine(model, load_adapter('naive'), ForwardKinematics(),
                               ImaginationConfig(composite_steps=steps))
    results = []
    bar = tqdm(total=len(clips) * chunks, desc='imagine', unit='chunk', disable=not progress)
    for index, clip in enumerate(clips):
        if clip.joints is None:
            raise ValueError(f'{clip.source}: no recorded joints; a compositing model is '
                             'evaluated along the recorded joints')
        engine.reset(InitialObservation(
            clip.images[0], clip.joints[0], float(np.clip(clip.poses[0, 6], 0, 1)),
            source=clip.source, calibration=clip.calibration if calibrated else None),
            seed=seed + index)
        predicted = []
        for chunk in range(chunks):
            first = chunk * frames_per_chunk
            keys = clip.joints[first:first + frames_per_chunk + 1]
            grips = np.clip(clip.poses[first:first + frames_per_chunk + 1, 6], 0.0, 1.0)
            weights = (np.arange(1, spf * frames_per_chunk + 1) / spf)
            lower = np.minimum(np.floor(weights).astype(int), frames_per_chunk)
            upper = np.minimum(lower + 1, frames_per_chunk)
            frac = (weights - lower)[:, None]
            joints = keys[lower] * (1 - frac) + keys[upper] * frac
            gripper = grips[lower] * (1 - frac[:, 0]) + grips[upper] * frac[:, 0]
            out = engine.step_joints(joints, gripper)
            predicted.append(out.images[spf - 1::spf])
            bar.update(1)
        results.append(np.concatenate(predicted))
    bar.close()
    return np.stack(results)


def copy_last(clips: Sequence[Clip], frames: int) -> np.ndarray:
    """Return the no-motion baseline: each observed frame repeated [N, T, V, H, W, 3]."""
    return np.stack([np.repeat(clip.images[:1], frames, axis=0) for clip in clips])


def vae_reconstruction(model: CtrlWorldModel, clips: Sequence[Clip], frames: int) -> np.ndarray:
    """Return recorded frames 1..T passed through the autoencoder [N, T, V, H, W, 3]."""
    out = []
    for clip in clips:
        recorded = clip.images[1:frames + 1, :model.config.num_views]
        images = torch.from_numpy(recorded).permute(0, 1, 4, 2, 3)
        with torch.no_grad():
            latents = model.encode_views(images.to(model.device))
            out.append(_to_uint8(model.decode_views(latents[None])[0]))
    return np.stack(out)


def score(predictions: Dict[str, np.ndarray], clips: Sequence[Clip],
          views: Sequence[str] = VIEW_NAMES, segment_frames: Optional[int] = None) -> Dict:
    """Return the metrics JSON: per method, per view and mean over views (see module doc).

    A method predicting fewer views (a single-view model) has None for the views it lacks
    and its mean is over its own views. ``per_clip`` holds every clip's value per method,
    view and metric (None where a view is not predicted or a clip has no moving pixels in
    it), in the order of ``clips``. With ``segment_frames`` (5 = one 1-s chunk),
    ``horizon`` holds per method the moving-region PSNR of each segment, mean over clips
    and views: how quality falls with the rollout's length.
    """
    methods, per_clip, horizon = {}, {}, {}
    for name, predicted in predictions.items():
        frames = predicted.shape[1]
        per_view: Dict[str, Dict[str, List[Optional[float]]]] = {
            v: {m: [] for m in METRICS} for v in views}
        segments: List[List[float]] = []
        for clip, clip_prediction in zip(clips, predicted):
            truth = _to_float(clip.images[1:frames + 1])  # [T, V, 3, H, W]
            first = _to_float(clip.images[0])
            guess = _to_float(clip_prediction)
            for view_index, view in enumerate(views):
                if view_index >= guess.shape[1]:
                    for metric in METRICS:
                        per_view[view][metric].append(None)
                    continue
                mask = moving_mask(truth[:, view_index], first[view_index])
                values = clip_metrics(guess[:, view_index], truth[:, view_index], mask)
                for metric in METRICS:
                    per_view[view][metric].append(values.get(metric))
                if segment_frames is not None and 'psnr_moving' in values:
                    segments.append(segment_psnr_moving(
                        guess[:, view_index], truth[:, view_index], mask, segment_frames))
        table = {view: {metric: _mean(values) for metric, values in per_view[view].items()}
                 for view in views}
        table['mean'] = {metric: _mean([table[v][metric] for v in views])
                         for metric in METRICS}
        methods[name] = table
        per_clip[name] = per_view
        if segment_frames is not None:
            horizon[name] = [float(value) for value in np.mean(segments, axis=0)]
    results = {'methods': methods, 'clips': len(clips), 'unavailable': dict(UNAVAILABLE),
               'per_clip': per_clip}
    if segment_frames is not None:
        results.update(horizon=horizon, horizon_segment_frames=segment_frames)
    return results


def _mean(values: Sequence[Optional[float]]) -> Optional[float]:
    present = [value for value in values if value is not None]
    return float(np.mean(present)) if present else None
