"""``ctrl-world bag``: play, replay the actions of, export and recover recorded episodes.

* ``bag play BAG [--rate R | --as-fast-as-possible] [--topics T ...] [--loop]``:
  republish the topics with their recorded stamps and ``/clock`` from the recorded
  times (an rclpy node; for users without rosbag2);
* ``bag replay-actions BAG [--out PATH] [--model M | --checkpoint DIR]``: feed the
  recorded commands open-loop into the world model from the first frame and write the
  imagined twin beside the recording (``<stem>.imagined.mcap``; no rclpy);
* ``bag export BAG --mp4 [--contact-sheet] [--out PATH]``: side-by-side mp4 of the three
  views and a PNG contact sheet;
* ``bag recover FILE... [--out PATH]``: rebuild closed episode files from what a killed
  writer left (in place, atomically; one JSON report per file, one per line).

Each prints one JSON object on stdout when done (``recover``: one per file). See
``msg_docs/bag_tools.md``.
"""

import argparse
import json
from pathlib import Path
import sys
from typing import Any, Dict, List, Optional, Sequence

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.errors import BagError
from ctrl_world_ros.bag.playback import PlaybackConfig, resolve_bag_path
from ctrl_world_ros.bag.topics import IMAGE_TOPICS, IMAGE_TYPE
from ctrl_world_ros.cli.arguments import add_command_group, add_quiet
from ctrl_world_ros.ros.node_config import CHOICES, WorldModelNodeConfig

EXPORT_EVERY = 15


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bag`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'bag',
        'play, replay the actions of, export or recover recorded episodes', __doc__)
    _add_play(commands)
    _add_replay(commands)
    _add_export(commands)
    _add_recover(commands)
    return parser


def _add_play(commands: argparse._SubParsersAction) -> None:
    play = commands.add_parser(
        'play', help='republish a recorded episode with its recorded times and /clock',
        description='Republish the topics of an MCAP episode (or any rosbag2 MCAP file) in '
                    'log-time order with their recorded header stamps, and publish /clock '
                    'from the recorded log times, paced at --rate. Each topic is offered '
                    'the QoS recorded in the file. Stops at the end (or, with --loop, on '
                    'SIGINT / SIGTERM) and prints a JSON summary.')
    play.add_argument('bag', metavar='BAG', help='an .mcap file or a rosbag2 folder holding one')
    pace = play.add_mutually_exclusive_group()
    pace.add_argument('--rate', type=float, default=1.0,
                      help='recorded seconds per wall second (default 1; 0 = as fast as '
                           'possible)')
    pace.add_argument('--as-fast-as-possible', action='store_true',
                      help='do not pace the messages (same as --rate 0)')
    play.add_argument('--topics', nargs='+', default=(), metavar='TOPIC',
                      help='republish only these topics (default: all)')
    play.add_argument('--loop', action='store_true',
                      help='start again after the last message, until stopped')
    play.add_argument('--no-clock', action='store_true',
                      help='do not publish /clock (a recorded /clock topic is then '
                           'republished like any other)')
    play.add_argument('--clock-topic', default=PlaybackConfig.clock_topic,
                      help='name of the published clock topic (default /clock)')
    play.add_argument('--delay', type=float, default=0.0, metavar='S',
                      help='wall seconds to wait before the first message (default 0)')
    play.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                      help='wait up to S seconds until every played topic with messages '
                           '(and /clock) has a subscriber (default 0: do not wait)')
    play.add_argument('--queue-depth', type=int, default=PlaybackConfig.min_queue_depth,
                      help='minimum publisher queue depth, keep last (default '
                           f'{PlaybackConfig.min_queue_depth})')
    add_quiet(play)
    play.add_argument('--ros-args', nargs=argparse.REMAINDER, default=None, dest='ros_args',
                      help='ROS arguments for the player node, e.g. --ros-args -r '
                           '/joint_states:=/robot/joint_states (must come last)')
    play.set_defaults(handler=run_play)


def _add_replay(commands: argparse._SubParsersAction) -> None:
    defaults = WorldModelNodeConfig()
    replay = commands.add_parser(
        'replay-actions', help="imagine a recording's commands open-loop; write its twin",
        description="Feed a recorded episode's commanded actions open-loop into the world "
                    'model from its first frame (images + joint state) and write the '
                    'imagined episode as an MCAP file with the same topics, so a real '
                    'recording can be compared with its imagined twin. No ROS graph needed.')
    replay.add_argument('bag', metavar='BAG', help='the recorded episode (.mcap)')
    replay.add_argument('--out', default=None, metavar='PATH',
                        help='the twin file (default: <stem>.imagined.mcap beside BAG)')
    replay.add_argument('--overwrite', action='store_true', help='replace an existing --out')
    model = replay.add_mutually_exclusive_group()
    model.add_argument('--model', default=None,
                       help="world model, as the node's model parameter: a config name "
                            "('default': the shipped model when the package has one; 'tiny', "
                            "'svd', 'random:NAME': RANDOM weights) or a checkpoint folder "
                            "(default 'default')")
    model.add_argument('--checkpoint', default=None, metavar='DIR',
                       help='a checkpoint folder (config.json + model.safetensors)')
    replay.add_argument('--device', default=defaults.device, help='torch device (default cpu)')
    replay.add_argument('--adapter', default=defaults.adapter,
                        help=f'joint-velocity adapter spec (default {defaults.adapter!r})')
    replay.add_argument('--sampler-preset', default=defaults.sampler_preset,
                        choices=CHOICES['sampler_preset'], help='diffusion sampler preset')
    replay.add_argument('--steps', type=int, default=0, help="sampler steps (0 = the preset's)")
    replay.add_argument('--guidance', type=float, default=0.0,
                        help="classifier-free guidance weight (0 = the preset's)")
    replay.add_argument('--history-mode', default=defaults.history_mode,
                        choices=CHOICES['history_mode'], help='history frame selection')
    replay.add_argument('--frame-fill', default=defaults.frame_fill,
                        choices=CHOICES['frame_fill'],
                        help='images between predicted frames')
    replay.add_argument('--seed', type=int, default=None,
                        help="rollout seed (default: the recording's episode seed, else 0)")
    replay.add_argument('--robot-model', default=defaults.robot_model,
                        choices=CHOICES['robot_model'], help='arm model')
    replay.add_argument('--velocity-units', default=defaults.velocity_units,
                        choices=CHOICES['velocity_units'],
                        help='units of the recorded joint velocities')
    replay.add_argument('--topic-preset', default='auto', choices=('auto', 'droid', 'zed'),
                        help='topic names of the recording and the twin (default auto)')
    replay.add_argument('--max-steps', type=int, default=0,
                        help='replay at most this many command steps (default 0: all)')
    replay.add_argument('--torch-threads', type=int, default=0,
                        help='torch CPU threads (default 0: torch default; 1 on a busy CPU)')
    add_quiet(replay)
    replay.set_defaults(handler=run_replay)


def _add_export(commands: argparse._SubParsersAction) -> None:
    export = commands.add_parser(
        'export', help='export the camera views to an mp4 and / or a PNG contact sheet',
        description='Write the views of an episode side by side into an mp4 (one frame per '
                    'image of the first view, at the recorded rate) and / or a PNG contact '
                    'sheet (one row every --every frames).')
    export.add_argument('bag', metavar='BAG', help='the episode (.mcap)')
    export.add_argument('--mp4', action='store_true', help='write the side-by-side mp4')
    export.add_argument('--contact-sheet', action='store_true', help='write the PNG sheet')
    export.add_argument('--out', default=None, metavar='PATH',
                        help='the mp4 (default: <stem>.mp4 beside BAG); with only '
                             '--contact-sheet, the PNG')
    export.add_argument('--sheet-out', default=None, metavar='PATH',
                        help='the PNG (default: the mp4 path with .png, or <stem>.png)')
    export.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                        help='image topics, left to right (default: the three DROID views, '
                             'else every image topic of the file)')
    export.add_argument('--fps', type=float, default=None,
                        help='mp4 frame rate (default: from the recorded times)')
    export.add_argument('--every', type=int, default=EXPORT_EVERY,
                        help=f'contact sheet: one row every N frames (default {EXPORT_EVERY})')
    export.add_argument('--no-labels', action='store_true',
                        help='contact sheet: no frame index / time on the rows')
    export.set_defaults(handler=run_export)


def _add_recover(commands: argparse._SubParsersAction) -> None:
    recover = commands.add_parser(
        'recover', help='rebuild closed episode files from what a killed writer left',
        description='Rebuild each FILE, an episode whose writer was killed (no MCAP footer '
                    'or summary), from every record wholly on disk that passes its checks '
                    '(at most the chunk being written is lost), and replace the file '
                    'atomically (or write --out). A closed file is left as it is, and so is '
                    'a file a running node is recording (it holds a lock on it). Prints one '
                    'JSON report per file, one per line: messages_kept, bytes_dropped, ... '
                    'Exit status 0 when every file is closed afterwards, 2 otherwise.')
    recover.add_argument('files', nargs='+', metavar='FILE', help='episode files (.mcap)')
    recover.add_argument('--out', default=None, metavar='PATH',
                         help='write the recovered file here and leave FILE as it is (only '
                              'with one FILE)')
    recover.set_defaults(handler=run_recover)


def _print_json(data: Dict[str, Any]) -> None:
    print(json.dumps(data))


def _as_value_error(error: Exception) -> ValueError:
    """Return ``error`` as the ValueError the ``ctrl-world`` entry point reports (exit 2)."""
    return ValueError(str(error))


def run_play(args: argparse.Namespace) -> int:
    """Handle ``bag play``: play the bag, print the JSON summary."""
    from ctrl_world_ros.ros.bag_player import play_bag, PlayerError

    config = PlaybackConfig(
        rate=0.0 if args.as_fast_as_possible else args.rate, topics=tuple(args.topics),
        loop=args.loop, clock=not args.no_clock, clock_topic=args.clock_topic,
        min_queue_depth=args.queue_depth, delay_s=args.delay,
        wait_for_subscribers_s=args.wait_for_subscribers)
    try:
        summary = play_bag(args.bag, config, progress=not args.quiet, ros_args=args.ros_args)
    except (BagError, PlayerError) as error:
        raise _as_value_error(error) from None
    _print_json(summary.to_dict())
    return 0


def run_replay(args: argparse.Namespace) -> int:
    """Handle ``bag replay-actions``: imagine the twin, print the JSON summary."""
    from ctrl_world_ros.rollout.replay import replay_actions, ReplayConfig
    from ctrl_world_ros.ros.world_model_setup import SetupError

    if args.checkpoint is not None and not Path(args.checkpoint).expanduser().is_dir():
        raise FileNotFoundError(f'no checkpoint folder at {args.checkpoint}')
    config = ReplayConfig(
        model=args.checkpoint or args.model or 'default', device=args.device,
        adapter=args.adapter, sampler_preset=args.sampler_preset, steps=args.steps,
        guidance=args.guidance, history_mode=args.history_mode, frame_fill=args.frame_fill,
        seed=args.seed, robot_model=args.robot_model, velocity_units=args.velocity_units,
        topic_preset=args.topic_preset, max_steps=args.max_steps,
        torch_threads=args.torch_threads)
    try:
        summary = replay_actions(args.bag, args.out, config, overwrite=args.overwrite,
                                 progress=not args.quiet)
    except (BagError, SetupError) as error:
        raise _as_value_error(error) from None
    _print_json(summary.to_dict())
    return 0


def _stem(path: Path) -> str:
    return path.name[:-len('.mcap')] if path.name.endswith('.mcap') else path.stem


def _with_suffix(path: Path, suffix: str) -> Path:
    """Return ``path`` with its last suffix replaced (kept when it is not .mp4 / .png)."""
    if path.suffix.lower() in ('.mp4', '.png'):
        return path.with_name(path.name[:-len(path.suffix)] + suffix)
    return path.with_name(path.name + suffix)


def export_topics(reader: EpisodeReader, requested: Optional[Sequence[str]]) -> List[str]:
    """Return the image topics to export: ``requested``, the DROID views, or every image topic."""
    available = reader.topics()
    if requested:
        return list(requested)  # checked by the reader, which names the file's topics
    if all(topic in available for topic in IMAGE_TOPICS):
        return list(IMAGE_TOPICS)
    images = [name for name, info in available.items() if info.msg_type == IMAGE_TYPE]
    if not images:
        raise ValueError(f'{reader.path.name} has no sensor_msgs/msg/Image topic; it has '
                         f'{sorted(available)}')
    return images


def run_export(args: argparse.Namespace) -> int:
    """Handle ``bag export``: write the mp4 and / or the contact sheet, print their paths."""
    from ctrl_world_ros.bag.export import export_contact_sheet, export_episode_video

    if not args.mp4 and not args.contact_sheet:
        raise ValueError('nothing to export: pass --mp4 and / or --contact-sheet')
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f'--fps must be > 0, got {args.fps}')
    if args.every < 1:
        raise ValueError(f'--every must be >= 1, got {args.every}')
    bag = resolve_bag_path(args.bag)
    try:
        with EpisodeReader(bag, require_episode=False) as reader:
            topics = export_topics(reader, args.topics)
        default = bag.with_name(_stem(bag))
        result: Dict[str, Any] = {'bag': str(bag), 'topics': topics}
        if args.mp4:
            mp4 = Path(args.out) if args.out else _with_suffix(default, '.mp4')
            video = export_episode_video(bag, mp4, topics=topics, fps=args.fps)
            result['mp4'] = {'path': str(video.path), 'frames': video.frame_count,
                             'width': video.width, 'height': video.height, 'fps': video.fps}
            base = mp4
        else:
            base = Path(args.out) if args.out else default
        if args.contact_sheet:
            png = Path(args.sheet_out) if args.sheet_out else _with_suffix(base, '.png')
            if args.mp4 and png.resolve() == Path(result['mp4']['path']).resolve():
                raise ValueError(f'the contact sheet and the mp4 would both be {png}')
            sheet = export_contact_sheet(bag, png, every=args.every, topics=topics,
                                         label=not args.no_labels)
            result['contact_sheet'] = {'path': str(sheet.path), 'rows': sheet.rows,
                                       'columns': sheet.columns, 'width': sheet.width,
                                       'height': sheet.height}
    except BagError as error:
        raise _as_value_error(error) from None
    _print_json(result)
    return 0


def recovery_json(path: Path, recovery: Any) -> Dict[str, Any]:
    """Return the JSON report of one file of ``bag recover`` (a ``FolderRecovery``)."""
    result: Dict[str, Any] = {'file': str(path)}
    report = recovery.report
    if report is None:
        result.update(recovered=False, error=recovery.error or recovery.skipped)
        return result
    result.update(
        recovered=not report.was_complete, output=str(report.output),
        was_complete=report.was_complete, messages_kept=report.messages_recovered,
        chunks_kept=report.chunks_recovered, bytes_dropped=report.discarded_bytes,
        source_bytes=report.source_bytes, stop_reason=report.stop_reason,
        topics=dict(sorted(report.topic_counts.items())))
    return result


def run_recover(args: argparse.Namespace) -> int:
    """Handle ``bag recover``: recover each file, print one JSON report per file."""
    from ctrl_world_ros.bag.recovery import (
        FolderRecovery, is_being_written, recover_episode, recover_file)

    if args.out is not None and len(args.files) != 1:
        raise ValueError(f'--out takes one FILE, got {len(args.files)}')
    failed = 0
    for name in args.files:
        path = Path(name)
        if not path.is_file():
            recovery = FolderRecovery(path, error=f'no episode file at {path}')
        elif args.out is not None:
            if is_being_written(path):
                recovery = FolderRecovery(path, skipped='a running writer holds its lock '
                                                        '(it is being recorded)')
            else:
                try:
                    recovery = FolderRecovery(path, report=recover_episode(path, args.out))
                except (BagError, OSError, ValueError) as error:
                    recovery = FolderRecovery(path, error=f'{type(error).__name__}: {error}')
        else:
            recovery = recover_file(path)
        if recovery.report is None:
            failed += 1
            print(f'ctrl-world: error: {recovery.describe()}', file=sys.stderr)
        _print_json(recovery_json(path, recovery))
    return 2 if failed else 0
