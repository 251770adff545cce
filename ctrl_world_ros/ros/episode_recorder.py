"""Record what a robot node publishes and receives: one MCAP file per episode.

Messages are serialised with ``rclpy.serialization.serialize_message`` and written as raw
CDR bytes by :class:`ctrl_world_ros.bag.EpisodeWriter`, stamped with the episode's
simulated time, so a file holds byte for byte the messages that went over the wire.
Thread-safe: a node records from its executor threads and its worker thread. Serialising,
writing, compressing and fsyncing happen on the recorder's own writer thread, in the
order ``record`` was called, so publishing never waits for the disk; ``close_episode``
waits until everything recorded before it is in the file.

While an episode is open its file is locked (:class:`ctrl_world_ros.bag.recovery.EpisodeFileLock`,
taken before the first byte is written), so the start-up recovery of another node recording
into the same folder leaves it alone; the kernel drops the lock when the process ends.

:func:`open_node_recorder` is a robot node's recording set-up: the start-up recovery of
the files a killed node left (:func:`recover_unclosed`), then the recorder.
"""

from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
import queue
import threading
from typing import Any, Dict, Optional, Sequence, Tuple, Union

from rclpy.serialization import serialize_message
import yaml

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.episode_writer import EpisodeSummary, EpisodeWriter
from ctrl_world_ros.bag.qos import QosLike
from ctrl_world_ros.bag.recovery import EpisodeFileLock, recover_folder
from ctrl_world_ros.ros.node_config import resolve_record_folder, RobotNodeConfig, SetupError

PathLike = Union[str, Path]


@dataclass(frozen=True)
class RecordedTopic:
    """A topic written to every episode file.

    Attributes:
        name: the resolved topic name.
        msg_type: 'pkg/msg/Type'.
        qos: the offered QoS (a preset name or ``ctrl_world_ros.bag.qos.QosProfile``).

    """

    name: str
    msg_type: str
    qos: QosLike = 'reliable'


def episode_file_name(index: int, moment: Optional[datetime] = None) -> str:
    """Return 'episode_<UTC yyyymmddThhmmss>_<index:04d>.mcap'."""
    moment = moment or datetime.now(timezone.utc)
    return f'episode_{moment.strftime("%Y%m%dT%H%M%S")}_{index:04d}.mcap'


class EpisodeRecorder:
    """Writes the node's episodes into ``folder``, one file per episode."""

    def __init__(self, folder: PathLike, topics: Sequence[RecordedTopic],
                 attachments: Optional[Dict[str, bytes]] = None,
                 labeller: str = 'world_model_node'):
        """Create ``folder`` if needed; ``attachments`` (name -> YAML bytes) go in every file.

        ``labeller`` is written as the labeller of the outcomes given to :meth:`close_episode`.
        """
        self._folder = Path(folder).expanduser()
        self._labeller = labeller
        self._folder.mkdir(parents=True, exist_ok=True)
        self._topics = tuple(topics)
        self._attachments = dict(attachments or {})
        self._lock = threading.Lock()
        self._writer: Optional[EpisodeWriter] = None
        self._errors: Dict[int, BaseException] = {}
        self._locks: Dict[int, EpisodeFileLock] = {}
        self._queue: 'queue.SimpleQueue' = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name='episode_recorder',
                                        daemon=True)
        self._thread.start()

    @property
    def folder(self) -> Path:
        """Return the recording folder."""
        return self._folder

    @property
    def path(self) -> Optional[Path]:
        """Return the file of the open episode (None between episodes)."""
        with self._lock:
            return self._writer.path if self._writer is not None else None

    def start_episode(self, index: int, metadata: EpisodeMetadata) -> Path:
        """Close any open episode, then start episode ``index``; return its file."""
        self.close_episode()
        path, lock = self._claim(episode_file_name(index))
        try:
            writer = EpisodeWriter(path, metadata, overwrite=True)  # the claimed empty file
        except BaseException:
            lock.release()
            raise
        try:
            for topic in self._topics:
                writer.register_topic(topic.name, topic.msg_type, topic.qos)
            for attachment, data in self._attachments.items():
                writer.add_attachment(attachment, 'application/yaml', data)
        except BaseException:
            writer.close()
            lock.release()
            raise
        with self._lock:
            self._writer = writer
            self._locks[id(writer)] = lock
        return path

    def _claim(self, name: str) -> Tuple[Path, EpisodeFileLock]:
        """Create a new, empty, locked file ``name`` (or name_1, ...); return it and its lock.

        Creating with O_EXCL claims the name against another node using the same folder.
        """
        suffix = 0
        while True:
            path = self._folder / (name if not suffix else
                                   name.replace('.mcap', f'_{suffix}.mcap'))
            suffix += 1
            try:
                with open(path, 'xb'):
                    pass
            except FileExistsError:
                continue
            try:
                return path, EpisodeFileLock(path)
            except BaseException:
                path.unlink()
                raise

    def record(self, topic: str, message: Any, time_ns: int) -> bool:
        """Queue one message at sim time ``time_ns``; return False when no episode is open.

        The message must not be changed afterwards (it is serialised on the writer thread).
        """
        with self._lock:
            if self._writer is None:
                return False
            self._queue.put((self._writer, 'write', (topic, message, max(int(time_ns), 0))))
            return True

    def end_chunk(self) -> None:
        """Push the messages of a finished chunk to disk (crash safety)."""
        with self._lock:
            if self._writer is not None:
                self._queue.put((self._writer, 'flush', None))

    def close_episode(self, outcome: Optional[str] = None) -> Optional[EpisodeSummary]:
        """Finish the open episode file (setting ``outcome`` if given); None if none open.

        Raises the first error the writer thread met in this episode, after closing.
        """
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is None:
            return None
        done = threading.Event()
        result: Dict[str, Any] = {}
        self._queue.put((writer, 'close', (outcome, result, done)))
        done.wait()
        with self._lock:
            lock = self._locks.pop(id(writer), None)
        if lock is not None:
            lock.release()  # the file is closed: nothing writes it any more
        error = self._errors.pop(id(writer), None) or result.get('error')
        if error is not None:
            raise error
        return result['summary']

    def _drain(self) -> None:
        """Writer thread: apply the queued operations in order."""
        while True:
            writer, operation, payload = self._queue.get()
            try:
                if operation == 'write':
                    if id(writer) not in self._errors:
                        topic, message, time_ns = payload
                        writer.write(topic, serialize_message(message), log_time_ns=time_ns)
                elif operation == 'flush':
                    if id(writer) not in self._errors:
                        writer.flush_chunk()
                else:
                    outcome, result, done = payload
                    try:
                        result['summary'] = writer.close(
                            outcome=outcome, labeller=self._labeller if outcome else '')
                    except Exception as error:  # noqa: B902 - re-raised by close_episode
                        result['error'] = error
                    finally:
                        done.set()
            except Exception as error:  # noqa: B902 - re-raised by close_episode
                self._errors.setdefault(id(writer), error)


def recover_unclosed(folder: Path, logger: Any) -> None:
    """Recover the unclosed episode files in ``folder`` and log what happened to each."""
    results = recover_folder(folder)
    for result in results:
        if result.report is not None:
            logger.warning(result.describe())
        elif result.skipped:
            logger.info(result.describe())
        else:
            logger.error(result.describe() + ' (left as it is)')
    if results:
        recovered = sum(result.report is not None for result in results)
        logger.info(f'start-up recovery in {folder}: {recovered} of {len(results)} unclosed '
                    'episode files recovered')


def open_node_recorder(config: RobotNodeConfig, topics: Sequence[RecordedTopic],
                       labeller: str, logger: Any) -> Optional[EpisodeRecorder]:
    """Return the recorder of a robot node's episodes (None: ``record_folder`` is '').

    The unclosed files of a killed node are recovered first (``recover_episodes``); every
    file carries the node's parameters as ``<NODE_NAME>.yaml``. ``logger`` is the node's.

    Raises:
        SetupError: the record folder cannot be written.

    """
    folder = resolve_record_folder(config.record_folder)
    if folder is None:
        logger.info("record_folder is '': episodes are not recorded")
        return None
    if config.recover_episodes:
        recover_unclosed(folder, logger)
    parameters = {config.NODE_NAME: {'ros__parameters': config.to_parameters()}}
    try:
        recorder = EpisodeRecorder(
            folder, topics, labeller=labeller,
            attachments={f'{config.NODE_NAME}.yaml': yaml.safe_dump(
                parameters, sort_keys=False).encode()})
    except OSError as error:
        raise SetupError(f'cannot record into record_folder {config.record_folder!r} '
                         f'({folder}): {error}') from None
    logger.info(f'recording every episode to {folder} (record_folder '
                f"{config.record_folder!r}; '' turns recording off)")
    return recorder
