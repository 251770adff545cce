"""Episode metadata: what produced an imagined episode and how it ended.

Stored in the episode's MCAP file as a metadata record named ``ctrl_world_episode``
(string values only, as MCAP requires). The writer writes one record when the file is
opened and a complete one again when it is closed; readers take the last record.
"""

from dataclasses import dataclass, field, fields, replace
from datetime import datetime, timezone
from types import MappingProxyType
from typing import Any, Dict, Mapping, Optional

EPISODE_METADATA_NAME = 'ctrl_world_episode'
EPISODE_FORMAT = 'ctrl_world_episode/1'
OUTCOMES = ('unlabelled', 'success', 'failure')
_FORMAT_KEY = 'format'


def utc_now_iso() -> str:
    """Return the current UTC time as ISO 8601 with milliseconds and a 'Z' suffix."""
    return iso_utc(datetime.now(timezone.utc))


def iso_utc(moment: datetime) -> str:
    """Return an aware datetime as ISO 8601 UTC, e.g. '2026-01-02T03:04:05.678Z'."""
    if moment.tzinfo is None:
        raise ValueError(f'datetime must be timezone-aware, got {moment!r}')
    text = moment.astimezone(timezone.utc).isoformat(timespec='milliseconds')
    return text.replace('+00:00', 'Z')


def _check_iso_utc(name: str, value: str) -> None:
    if not value:
        return
    try:
        moment = datetime.fromisoformat(value)
    except ValueError:
        raise ValueError(f'{name} must be ISO 8601, got {value!r}') from None
    if moment.utcoffset() is None or moment.utcoffset().total_seconds() != 0:
        raise ValueError(f'{name} must be in UTC (suffix Z or +00:00), got {value!r}')


@dataclass(frozen=True)
class EpisodeMetadata:
    """How an episode was produced and how it ended.

    Attributes:
        model_name: world-model configuration name, e.g. 'small' or 'svd'.
        checkpoint_hash: hash of the checkpoint file ('' when untrained / unknown).
        seed: random seed of the rollout, None when not seeded.
        start_time: ISO 8601 UTC wall-clock time the episode started ('' = unknown).
        instruction: the language instruction of the task.
        initial_observation: source of the first frames (a path, a dataset episode id...).
        outcome: 'unlabelled', 'success' or 'failure'.
        labeller: who or what set the outcome (a person, a success detector...).
        labelled_at: ISO 8601 UTC time the outcome was set ('' = never).
        end_time: ISO 8601 UTC wall-clock time the episode file was closed ('' = open).
        extra: further string fields (keys must not clash with the fields above).

    """

    model_name: str
    checkpoint_hash: str = ''
    seed: Optional[int] = None
    start_time: str = ''
    instruction: str = ''
    initial_observation: str = ''
    outcome: str = 'unlabelled'
    labeller: str = ''
    labelled_at: str = ''
    end_time: str = ''
    extra: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self):
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name in ('seed', 'extra'):
                continue
            if not isinstance(value, str):
                raise TypeError(f'{item.name} must be a str, got {value!r}')
        if not self.model_name:
            raise ValueError('model_name must not be empty')
        if self.seed is not None and (isinstance(self.seed, bool)
                                      or not isinstance(self.seed, int)):
            raise TypeError(f'seed must be an int or None, got {self.seed!r}')
        if self.outcome not in OUTCOMES:
            raise ValueError(f'outcome must be one of {OUTCOMES}, got {self.outcome!r}')
        for name in ('start_time', 'labelled_at', 'end_time'):
            _check_iso_utc(name, getattr(self, name))
        reserved = {item.name for item in fields(self)} | {_FORMAT_KEY}
        extra = dict(self.extra)
        for key, value in extra.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(f'extra must map str to str, got {key!r}: {value!r}')
            if key in reserved:
                raise ValueError(f'extra key {key!r} clashes with a metadata field')
        object.__setattr__(self, 'extra', MappingProxyType(extra))

    def to_record(self) -> Dict[str, str]:
        """Return the MCAP metadata record data (every value a string)."""
        record = {_FORMAT_KEY: EPISODE_FORMAT}
        for item in fields(self):
            if item.name == 'extra':
                continue
            value = getattr(self, item.name)
            record[item.name] = '' if value is None else str(value)
        record.update(self.extra)
        return record

    @classmethod
    def from_record(cls, record: Mapping[str, str]) -> 'EpisodeMetadata':
        """Parse an MCAP metadata record written by ``to_record``."""
        if record.get(_FORMAT_KEY) != EPISODE_FORMAT:
            raise ValueError(
                f'metadata record format is {record.get(_FORMAT_KEY)!r}, '
                f'expected {EPISODE_FORMAT!r}')
        data: Dict[str, Any] = {k: v for k, v in record.items() if k != _FORMAT_KEY}
        seed = data.get('seed', '')
        try:
            data['seed'] = int(seed) if seed != '' else None
        except ValueError:
            raise ValueError(f'seed must be an integer, got {seed!r}') from None
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'EpisodeMetadata':
        """Build from a plain dict; keys that are not fields go to ``extra`` (as strings)."""
        names = {item.name for item in fields(cls)} - {'extra'}
        known = {k: v for k, v in data.items() if k in names}
        extra = dict(data.get('extra', {}) or {})
        extra.update({str(k): str(v) for k, v in data.items()
                      if k not in names and k not in ('extra', _FORMAT_KEY)})
        return cls(**known, extra=extra)

    def to_dict(self) -> Dict[str, Any]:
        """Return the fields as a plain dict (``extra`` as a dict)."""
        result = {item.name: getattr(self, item.name) for item in fields(self)}
        result['extra'] = dict(self.extra)
        return result

    def with_changes(self, **changes: Any) -> 'EpisodeMetadata':
        """Return a copy with some fields replaced (validated again)."""
        return replace(self, **changes)
