"""Open-loop replay: a recorded episode's commands fed to the world model from its first frame.

The recorded command messages (joint velocities, gripper positions, DROID actions, action
chunks on the topics of a topic preset) are read in log-time order and batched into
chunks exactly as the world-model node batches what it receives (the same
``CommandBuffer``: same checks, DROID rescaling, chunk boundaries at ``chunk_steps`` and
at chunk messages). Wall-clock chunk timeouts do not exist in a file: a partial chunk
closes only at a chunk message or at the end. The chunks are imagined one after the
other by an ``ImaginationEngine`` started from the episode's first images and joint
state, and the imagined twin is written as an episode file with the node's topics,
types, QoS and stamps (step k at the recorded step-0 stamp + k / 15 s), plus a copy of
the recorded commands, so ``EpisodeReader`` reads the recording and its twin alike.

Plain Python: the engine is built as the node builds it (``rollout.session`` from
``rollout.settings.ImaginationSettings``), the messages are read with the node's command
helpers (``rollout.command_messages``); no rclpy.
"""

from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
import sys
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple, Union

import numpy as np
import torch
from tqdm import tqdm
import yaml

from ctrl_world_ros.bag import message_dicts
from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.episode_reader import EpisodeReader, stamp_ns, TopicInfo
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.bag.playback import resolve_bag_path
from ctrl_world_ros.bag.qos import output_queue_depth, QosProfile
from ctrl_world_ros.bag.topics import (
    CAMERA_INFO_TYPE, CLOCK_TYPE, IMAGE_TYPE, JOINT_STATE_TYPE, POSE_STAMPED_TYPE,
    resolve_topics, TOPIC_PRESETS, TopicNames)
from ctrl_world_ros.robot.actions import CONTROL_HZ, step_time_ns
from ctrl_world_ros.robot.camera import pinhole_intrinsics, VIEWS
from ctrl_world_ros.robot.description import gripper_to_finger, RobotDescription
from ctrl_world_ros.rollout.command_buffer import (
    CommandBuffer, CommandBufferConfig, CommandChunk, CommandResult, VELOCITY_UNITS)
from ctrl_world_ros.rollout.command_messages import float_array, trajectory_chunk
from ctrl_world_ros.rollout.engine import ChunkPrediction
from ctrl_world_ros.rollout.session import (
    build_engine, load_world_model, observation_from_episode)
from ctrl_world_ros.rollout.settings import check_choice, ImaginationSettings

TWIN_SUFFIX = '.imagined.mcap'
TOPIC_PRESET_CHOICES = ('auto', *TOPIC_PRESETS)
SETTINGS_ATTACHMENT = 'replay_actions.yaml'


@dataclass(frozen=True)
class ReplayConfig:
    """Settings of an open-loop replay; the engine fields mean what the node's parameters do.

    Attributes:
        model: as the node's ``model`` parameter: a config name ('default' is the shipped
            model when the package has one; 'tiny', 'svd', 'random:NAME' have random
            weights) or a checkpoint folder.
        device: torch device.
        adapter: joint-velocity adapter spec ('tracking', 'naive', 'mlp', 'official:PATH').
        sampler_preset: a name of ``SAMPLER_PRESETS`` ('fast', 'official', 'accurate', ...).
        steps: sampler steps (0 = the preset's).
        guidance: classifier-free guidance weight (0 = the preset's).
        history_mode: 'stride' or 'pose'.
        frame_fill: 'hold' or 'interpolate'.
        seed: seed of the rollout (and of random weights); None = the recorded episode's
            seed (its metadata), else 0. With the same seed, model and settings, the replay
            of an imagined episode reproduces it.
        robot_model: 'fr3' or 'panda'.
        joint_prefix: joint name prefix ('auto' = '<robot_model>_').
        chunk_steps: control steps per chunk.
        velocity_units: 'droid' or 'rad_s' (units of the recorded joint velocities).
        topic_preset: topic names of the recording and the twin: 'droid', 'zed', or 'auto'
            ('zed' when the file has the ZED camera topics and not the DROID ones).
        max_steps: replay at most this many command steps (0 = all).
        torch_threads: torch CPU threads (0 = torch default).

    """

    model: str = 'default'
    device: str = 'cpu'
    adapter: str = 'tracking'
    sampler_preset: str = 'fast'
    steps: int = 0
    guidance: float = 0.0
    history_mode: str = 'stride'
    frame_fill: str = 'hold'
    seed: Optional[int] = None
    robot_model: str = 'fr3'
    joint_prefix: str = 'auto'
    chunk_steps: int = 15
    velocity_units: str = 'droid'
    topic_preset: str = 'auto'
    max_steps: int = 0
    torch_threads: int = 0

    def __post_init__(self):
        if self.seed is not None and (isinstance(self.seed, bool)
                                      or not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f'seed must be an integer >= 0 or None, got {self.seed!r}')
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) \
                or self.max_steps < 0:
            raise ValueError(f'max_steps must be an integer >= 0 (0 = all), got '
                             f'{self.max_steps!r}')
        if self.topic_preset not in TOPIC_PRESET_CHOICES:
            raise ValueError(f'topic_preset must be one of {TOPIC_PRESET_CHOICES}, got '
                             f'{self.topic_preset!r}')
        check_choice('velocity_units', self.velocity_units, VELOCITY_UNITS)
        self.imagination(seed=0)  # validates every engine field

    def imagination(self, seed: int) -> ImaginationSettings:
        """Return the settings that build the engine, as the node's (raises ValueError if bad)."""
        return ImaginationSettings(
            model=self.model, device=self.device, adapter=self.adapter,
            sampler_preset=self.sampler_preset, steps=self.steps, guidance=self.guidance,
            history_mode=self.history_mode, frame_fill=self.frame_fill, seed=seed,
            robot_model=self.robot_model, joint_prefix=self.joint_prefix,
            chunk_steps=self.chunk_steps, torch_threads=self.torch_threads)


@dataclass(frozen=True)
class RecordedCommands:
    """The commands of a recording, batched as the node batches them.

    Attributes:
        chunks: the chunks, in order (the last may be partial).
        topics: the command topics found in the file.
        message_count: command messages read.
        warnings: (message, repeats) of every refusal or correction, in first-seen order.

    """

    chunks: Tuple[CommandChunk, ...]
    topics: Tuple[str, ...]
    message_count: int
    warnings: Tuple[Tuple[str, int], ...] = ()

    @property
    def num_steps(self) -> int:
        """Return the number of command steps."""
        return sum(chunk.num_steps for chunk in self.chunks)


@dataclass(frozen=True)
class ReplaySummary:
    """What a replay wrote.

    Attributes:
        out: the imagined twin's episode file.
        source: the recording replayed.
        steps: imagined control steps (step 0, the first frame, not counted).
        chunks: chunks imagined.
        seed: the rollout seed used.
        model: the model's config name; ``random_weights`` whether it was untrained.
        message_count: messages in the twin.
        seconds_per_chunk: mean wall seconds per imagined chunk.
        warnings: refused or corrected commands, (message, repeats).

    """

    out: Path
    source: Path
    steps: int
    chunks: int
    seed: int
    model: str
    random_weights: bool
    message_count: int
    seconds_per_chunk: float
    warnings: Tuple[Tuple[str, int], ...] = field(default_factory=tuple)

    def to_dict(self) -> Dict[str, Any]:
        """Return the summary as JSON-ready values."""
        data = asdict(self)
        data.update(out=str(self.out), source=str(self.source),
                    seconds_per_chunk=round(self.seconds_per_chunk, 4),
                    warnings=[{'message': text, 'count': count} for text, count in self.warnings])
        return data


def twin_path(bag: Union[str, Path]) -> Path:
    """Return the default file of a recording's twin: ``<stem>.imagined.mcap`` beside it."""
    bag = Path(bag)
    stem = bag.name[:-len('.mcap')] if bag.name.endswith('.mcap') else bag.name
    return bag.with_name(stem + TWIN_SUFFIX)


def resolve_topic_preset(requested: str, available: Iterable[str]) -> str:
    """Return 'droid' or 'zed' for ``requested`` ('auto' looks at the file's image topics)."""
    if requested != 'auto':
        return requested
    names = set(available)
    droid = resolve_topics('droid', {}).images
    zed = resolve_topics('zed', {}).images
    if not all(t in names for t in droid) and all(t in names for t in zed):
        return 'zed'
    return 'droid'


def _kind(text: str) -> str:
    return ''.join(c for c in text if not c.isdigit())


def recorded_commands(reader: EpisodeReader, topics: TopicNames, description: RobotDescription,
                      chunk_steps: int = 15, velocity_units: str = 'droid',
                      initial_gripper: float = 0.0, max_steps: int = 0) -> RecordedCommands:
    """Read the command messages of ``reader`` and batch them into chunks (see module doc).

    Args:
        reader: the recording.
        topics: its topic names (the command topics are read, those present).
        description: the arm (joint names of action-chunk messages).
        chunk_steps: control steps per chunk.
        velocity_units: 'droid' or 'rad_s'.
        initial_gripper: gripper command until the first recorded one (the first frame's).
        max_steps: keep at most this many steps (0 = all).

    """
    available = reader.topics()
    handlers = {topics.gripper: 'gripper', topics.joint_velocity: 'velocity',
                topics.action: 'action', topics.action_chunk: 'chunk'}
    present = tuple(name for name in handlers if name in available)
    buffer = CommandBuffer(CommandBufferConfig(
        chunk_steps=chunk_steps, timeout_s=1.0, max_queued_steps=2 * chunk_steps,
        velocity_units=velocity_units, initial_gripper=initial_gripper),
        clock=lambda: 0.0)  # a file has no wall-clock gaps: chunks never time out
    chunks: List[CommandChunk] = []
    counts: Counter = Counter()
    first_text: Dict[str, str] = {}
    messages = 0

    def note(topic: str, result: CommandResult) -> None:
        for warning in result.warnings:
            key = f'{topic}: {_kind(warning)}'
            first_text.setdefault(key, f'{topic}: {warning}')
            counts[key] += 1

    for item in (reader.messages(present) if present else ()):
        messages += 1
        kind = handlers[item.topic]
        if kind == 'gripper':
            result = buffer.add_gripper(float_array(item.message))
        elif kind == 'velocity':
            result = buffer.add_velocity(float_array(item.message))
        elif kind == 'action':
            result = buffer.add_action(float_array(item.message))
        else:
            try:
                velocities, gripper = trajectory_chunk(item.message, description.joint_names,
                                                       description.gripper_joint_name)
            except ValueError as error:
                result = CommandResult(warnings=[f'chunk refused: {error}'])
            else:
                result = buffer.add_chunk(velocities, gripper)
        note(item.topic, result)
        while True:
            chunk = buffer.pop_chunk()
            if chunk is None:
                break
            chunks.append(chunk)
    while True:
        chunk = buffer.flush()
        if chunk is None:
            break
        chunks.append(chunk)
    if max_steps:
        chunks = _limit(chunks, max_steps)
    warnings = tuple((first_text[key], counts[key]) for key in first_text)
    return RecordedCommands(tuple(chunks), present, messages, warnings)


def _limit(chunks: List[CommandChunk], max_steps: int) -> List[CommandChunk]:
    kept, left = [], max_steps
    for chunk in chunks:
        if left <= 0:
            break
        if chunk.num_steps > left:
            chunk = CommandChunk(chunk.velocities[:left], chunk.gripper[:left], chunk.reason)
        kept.append(chunk)
        left -= chunk.num_steps
    return kept


# ------------------------------------------------------------- the node's output messages

def stand_in_camera_info(height: int, width: int) -> Dict[str, Any]:
    """Return the fields of the node's stand-in pinhole ``CameraInfo`` for a view size."""
    k = pinhole_intrinsics(height, width)
    projection = np.zeros((3, 4))
    projection[:, :3] = k
    return {'height': height, 'width': width, 'distortion_model': 'plumb_bob',
            'd': [0.0] * 5, 'k': k.reshape(-1).tolist(), 'r': np.eye(3).reshape(-1).tolist(),
            'p': projection.reshape(-1).tolist()}


class ImaginedStepWriter:
    """Writes one control step of imagined observations as the node publishes them."""

    def __init__(self, writer: EpisodeWriter, topics: TopicNames, description: RobotDescription,
                 chunk_steps: int):
        self._writer = writer
        self._topics = topics
        self._description = description
        self._names = list(description.joint_names) + [description.gripper_joint_name]
        offered = QosProfile(depth=output_queue_depth(chunk_steps))  # as the node offers
        outputs = [(name, IMAGE_TYPE) for name in topics.images]
        outputs += [(name, CAMERA_INFO_TYPE) for name in topics.camera_infos]
        outputs += [(topics.joint_states, JOINT_STATE_TYPE),
                    (topics.cartesian_pose, POSE_STAMPED_TYPE), (topics.clock, CLOCK_TYPE)]
        for name, msg_type in outputs:
            writer.register_topic(name, msg_type, offered)
        self.last_finger = 0.0

    def step(self, views: np.ndarray, joints, joint_rates, finger: float, finger_rate: float,
             pose, time_ns: int) -> None:
        """Write one step: views [V, H, W, 3], joints [7] rad (+ rates), finger m, pose [6]."""
        write = self._writer.write
        topics = self._topics
        for view_name, view, image_topic, info_topic in zip(
                VIEWS, views, topics.images, topics.camera_infos):
            frame = f'{view_name}_camera_optical_frame'
            write(image_topic, message_dicts.image(view, time_ns, frame), time_ns)
            info = stand_in_camera_info(view.shape[0], view.shape[1])
            write(info_topic, message_dicts.camera_info(info, time_ns, frame), time_ns)
        write(topics.joint_states, message_dicts.joint_state(
            self._names, list(joints) + [finger], list(joint_rates) + [finger_rate], time_ns),
            time_ns)
        write(topics.cartesian_pose,
              message_dicts.pose(pose, time_ns, self._description.base_link), time_ns)
        write(topics.clock, message_dicts.clock(time_ns), time_ns)

    def chunk(self, prediction: ChunkPrediction, start_ns: int) -> None:
        """Write every step of a predicted chunk, stamped from the episode start ``start_ns``."""
        fingers = np.asarray(gripper_to_finger(prediction.gripper_position), np.float64)
        rates = np.diff(np.concatenate([[self.last_finger], fingers])) * CONTROL_HZ
        self.last_finger = float(fingers[-1])
        for index in range(prediction.num_steps):
            self.step(prediction.images[index], prediction.joint_position[index],
                      prediction.joint_velocity[index], fingers[index], rates[index],
                      prediction.pose[index],
                      step_time_ns(start_ns, int(prediction.steps[index])))
        self._writer.flush_chunk()


def _first_stamp_ns(reader: EpisodeReader, topic: str) -> int:
    for item in reader.messages(topic):
        header = getattr(item.message, 'header', None)
        return stamp_ns(header) if header is not None else item.log_time_ns
    raise ValueError(f'{reader.path}: topic {topic} has no messages')


def _copied_qos(info: TopicInfo):
    return info.offered_qos_profiles or 'reliable'


def replay_actions(bag: Union[str, Path], out: Optional[Union[str, Path]] = None,
                   config: ReplayConfig = None, *, overwrite: bool = False,
                   progress: bool = True,
                   log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)
                   ) -> ReplaySummary:
    """Imagine a recording's commands open-loop from its first frame; write the twin.

    Args:
        bag: the recorded episode (an MCAP file, or a rosbag2 folder holding one).
        out: the twin's file (default: ``twin_path(bag)``, ``<stem>.imagined.mcap``).
        config: model, engine and topic settings.
        overwrite: replace an existing ``out``.
        progress: show a tqdm progress bar (stderr).
        log: where warnings go (refused commands, untrained weights).

    Raises:
        FileNotFoundError: no bag.
        ValueError: nothing to replay, ``out`` exists or is the bag, or bad settings.
        BagError: the bag is not a readable MCAP file.
        SetupError: the model, adapter or first frame cannot be loaded.

    """
    config = config or ReplayConfig()
    source = resolve_bag_path(bag)
    out = Path(out).expanduser() if out is not None else twin_path(source)
    if out.resolve() == source.resolve():
        raise ValueError(f'--out {out} is the recording itself; choose another file')
    if out.exists() and not overwrite:
        raise ValueError(f'{out} exists; pass --overwrite to replace it')
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    with EpisodeReader(source, require_episode=False) as reader:
        available = reader.topics()
        recorded = reader.metadata
        preset = resolve_topic_preset(config.topic_preset, available)
        seed = config.seed
        if seed is None:
            seed = recorded.seed if recorded is not None and recorded.seed is not None else 0
        imagination = config.imagination(seed=seed)
        topics = resolve_topics(preset, {})
        description = imagination.robot_description()
        observation = observation_from_episode(source, topics, description)
        joint_topic = topics.joint_states if topics.joint_states in available else None
        if joint_topic is None:
            raise ValueError(f'{source}: no joint states on {topics.joint_states}')
        start_ns = _first_stamp_ns(reader, joint_topic)
        commands = recorded_commands(reader, topics, description, imagination.chunk_steps,
                                     config.velocity_units, observation.gripper_position,
                                     config.max_steps)
        command_topics = [topics.gripper, topics.joint_velocity, topics.action,
                          topics.action_chunk, topics.instruction]
        copied = [name for name in command_topics if name in available]
        copied_qos = {name: _copied_qos(available[name]) for name in copied}
        copied_types = {name: available[name].msg_type for name in copied}
        copied_messages = list(reader.raw_messages(copied)) if copied else []
    if not commands.chunks:
        looked = [topics.joint_velocity, topics.gripper, topics.action, topics.action_chunk]
        raise ValueError(f'{source}: no usable commands on {looked}; nothing to replay'
                         + (f' ({commands.warnings[0][0]})' if commands.warnings else ''))
    for text, count in commands.warnings:
        log(f'replay: {text}' + (f' ({count - 1} more like this)' if count > 1 else ''))

    loaded = load_world_model(imagination.model, imagination.device, seed)
    if loaded.random_weights:
        log(f'WARNING: model {loaded.source!r} is a config name: RANDOM, untrained weights; '
            'the imagined twin is noise. Pass a checkpoint folder for real predictions.')
    engine = build_engine(imagination, loaded.model)
    observation = replace(observation, source=f'mcap:{source}')
    state = engine.reset(observation, seed=seed)
    metadata = EpisodeMetadata(
        model_name=loaded.name, checkpoint_hash=loaded.checkpoint_hash, seed=seed,
        instruction=observation.instruction, initial_observation=observation.source,
        extra={'replay': 'open_loop_actions', 'replayed_from': str(source),
               'source_model_name': recorded.model_name if recorded is not None else '',
               'model_source': loaded.source,
               'random_weights': str(loaded.random_weights).lower(),
               'adapter': imagination.adapter, 'sampler_preset': imagination.sampler_preset,
               'sim_start_ns': str(start_ns), 'command_steps': str(commands.num_steps)})
    settings = {'source': str(source), 'topic_preset': preset, 'seed': seed,
                **{k: v for k, v in asdict(config).items() if k != 'seed'}}
    timings: List[float] = []
    with EpisodeWriter(out, metadata, overwrite=overwrite) as writer:
        writer.add_attachment(SETTINGS_ATTACHMENT, 'application/yaml',
                              yaml.safe_dump(settings, sort_keys=False).encode())
        twin = ImaginedStepWriter(writer, topics, description, imagination.chunk_steps)
        for name in copied:
            writer.register_topic(name, copied_types[name], copied_qos[name])
        twin.last_finger = float(gripper_to_finger(state.gripper_position))
        twin.step(engine.image, state.joint_position, np.zeros(7), twin.last_finger, 0.0,
                  state.pose, start_ns)
        for message in copied_messages:
            writer.write(message.topic, message.data, message.log_time_ns,
                         publish_time_ns=message.publish_time_ns)
        writer.flush_chunk()
        bar = tqdm(commands.chunks, unit='chunk', desc=f'imagine {source.name}',
                   disable=not progress, file=sys.stderr)
        for chunk in bar:
            started = time.perf_counter()
            prediction = engine.step(chunk.velocities, chunk.gripper)
            timings.append(time.perf_counter() - started)
            twin.chunk(prediction, start_ns)
        bar.close()
        summary = writer.close()
    return ReplaySummary(
        out=out, source=source, steps=commands.num_steps, chunks=len(commands.chunks),
        seed=seed, model=loaded.name, random_weights=loaded.random_weights,
        message_count=summary.message_count,
        seconds_per_chunk=float(np.mean(timings)) if timings else 0.0,
        warnings=commands.warnings)
