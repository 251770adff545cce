"""Recover an episode file whose writer was killed (no summary, maybe a torn last chunk).

A killed writer leaves the header, the episode metadata and every chunk it flushed; the
chunk it was writing may be cut off. ``recover_episode`` keeps every record that is wholly
on disk and passes its checks (chunk CRC, decompression) and writes a valid, closed
MCAP file from them: at most the chunk in progress is lost.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Union

from ctrl_world_ros.bag.episode_metadata import utc_now_iso
from ctrl_world_ros.bag.errors import RecoveryError
from ctrl_world_ros.bag.rewrite import (
    copy_episode, IntactScan, MCAP_MAGIC, replace_atomically)

_FOOTER_LENGTH = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary start/offset, CRC


@dataclass(frozen=True)
class RecoveryReport:
    """What a recovery found and wrote.

    Attributes:
        source: the damaged file.
        output: the recovered file (``source`` when recovered in place).
        was_complete: the source was already a closed file (nothing was lost).
        chunks_recovered: chunks in the recovered file.
        messages_recovered: messages in the recovered file.
        topic_counts: messages recovered per topic.
        source_bytes: size of the source in bytes.
        intact_bytes: bytes of the source up to the end of its last intact record.
        stop_reason: why reading the source stopped.

    """

    source: Path
    output: Path
    was_complete: bool
    chunks_recovered: int
    messages_recovered: int
    topic_counts: Dict[str, int]
    source_bytes: int
    intact_bytes: int
    stop_reason: str

    @property
    def discarded_bytes(self) -> int:
        """Return the bytes of the source after its last intact record."""
        return self.source_bytes - self.intact_bytes


def is_complete(path: Union[str, Path]) -> bool:
    """Return True when an MCAP file ends with a footer and the closing magic."""
    path = Path(path)
    size = path.stat().st_size
    tail_length = _FOOTER_LENGTH + len(MCAP_MAGIC)
    if size < len(MCAP_MAGIC) + tail_length:
        return False
    with open(path, 'rb') as stream:
        start = stream.read(len(MCAP_MAGIC))
        stream.seek(-tail_length, 2)
        tail = stream.read(tail_length)
    return start == MCAP_MAGIC and tail.endswith(MCAP_MAGIC) and tail[0] == 0x02


def recover_episode(path: Union[str, Path],
                    out_path: Optional[Union[str, Path]] = None) -> RecoveryReport:
    """Rebuild a valid episode file from what a killed writer left.

    Args:
        path: the episode file.
        out_path: where to write the recovered file; default: replace ``path`` atomically
            (a closed file is then left as it is).

    Returns:
        the chunks and messages recovered. The recovered metadata gets the extra fields
        ``recovered_at`` (ISO 8601 UTC) and ``recovered_discarded_bytes``.

    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no episode file at {path}')
    scan = IntactScan(path).run()
    metadata = scan.episode_metadata()
    if scan.complete and out_path is None:
        return _report(scan, path)
    discarded = scan.file_size - scan.intact_bytes
    extra = dict(metadata.extra)
    if not scan.complete:
        extra.update(recovered_at=utc_now_iso(), recovered_discarded_bytes=str(discarded))
    metadata = metadata.with_changes(extra=extra)
    if out_path is None:
        report = replace_atomically(path, metadata, require_complete=False,
                                    expected_messages=scan.messages)
    else:
        report = copy_episode(path, Path(out_path), metadata)
    if report.messages != scan.messages:
        raise RecoveryError(
            f'recovery of {path} wrote {report.messages} of {scan.messages} intact messages')
    return _report(scan, report.output)


def _report(scan: IntactScan, output: Path) -> RecoveryReport:
    return RecoveryReport(
        source=scan.path, output=output, was_complete=scan.complete,
        chunks_recovered=scan.chunks, messages_recovered=scan.messages,
        topic_counts=dict(scan.topic_counts), source_bytes=scan.file_size,
        intact_bytes=scan.intact_bytes, stop_reason=scan.stop_reason)
