"""The JSON file the fitted adapters (``tracking``, ``impedance``) are saved to and read from.

A file holds one JSON object: the ``format`` and ``version`` fields naming the adapter
kind and its layout, the kind's own fields, then the free-form fit ``metadata``.
:class:`JsonFileAdapter` writes, reads and checks that frame; each kind says what goes
inside it (:meth:`JsonFileAdapter._json_fields`, :meth:`JsonFileAdapter._from_json_fields`).
"""

import abc
import json
from pathlib import Path
from typing import Optional, Type, TypeVar, Union

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter

PathLike = Union[str, Path]

_Adapter = TypeVar('_Adapter', bound='JsonFileAdapter')


class JsonFileAdapter(JointVelocityAdapter):
    """An adapter saved as one JSON object (module doc).

    Attributes:
        file_format: value of the file's ``format`` field.
        file_version: version of the file's layout (its ``version`` field).
        file_kind: the kind in messages, e.g. ``'tracking adapter'``.
        metadata: fit summary, free form (the file's ``metadata`` field).

    """

    file_format: str = ''
    file_version: int = 0
    file_kind: str = 'adapter'
    metadata: dict

    @abc.abstractmethod
    def _json_fields(self) -> dict:
        """Return the kind's own JSON-ready fields (between the version and the metadata)."""

    @classmethod
    @abc.abstractmethod
    def _from_json_fields(cls: Type[_Adapter], data: dict, source: str) -> _Adapter:
        """Build from the kind's fields of checked ``data`` (KeyError, TypeError: malformed)."""

    def to_json(self) -> dict:
        """Return the JSON-ready description: format, version, the kind's fields, metadata."""
        return {
            'format': self.file_format,
            'version': self.file_version,
            **self._json_fields(),
            'metadata': self.metadata,
        }

    def save(self, path: PathLike) -> Path:
        """Write the adapter as JSON to ``path`` (parent folders created)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=1) + '\n', encoding='utf-8')
        return path

    @classmethod
    def check_json(cls, data: dict, source: str) -> None:
        """Check that ``data`` is a description of this kind, in the layout read here.

        Raises:
            ValueError: not a dict, another ``format`` or another ``version``.

        """
        if not isinstance(data, dict) or data.get('format') != cls.file_format:
            article = 'an' if cls.file_kind[:1] in 'aeiou' else 'a'
            raise ValueError(f'{source}: not {article} {cls.file_kind.replace(" ", "-")} file '
                             f'(format field '
                             f'{data.get("format") if isinstance(data, dict) else None!r}, '
                             f'expected {cls.file_format!r})')
        if data.get('version') != cls.file_version:
            raise ValueError(f'{source}: unsupported version {data.get("version")!r} '
                             f'(expected {cls.file_version})')

    @classmethod
    def from_json(cls: Type[_Adapter], data: dict, source: Optional[str] = None) -> _Adapter:
        """Build from :meth:`to_json` output (``source`` names it in messages; default: the kind).

        Raises:
            ValueError: not a description of this kind (:meth:`check_json`), or malformed.

        """
        source = cls.file_kind if source is None else source
        cls.check_json(data, source)
        try:
            return cls._from_json_fields(data, source)
        except (KeyError, TypeError) as error:
            raise ValueError(f'{source}: malformed {cls.file_kind} ({error})') from error

    @classmethod
    def load(cls: Type[_Adapter], path: PathLike) -> _Adapter:
        """Read an adapter written by :meth:`save`.

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: the file is not a valid JSON description of this kind.

        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no {cls.file_kind} file at {path}')
        try:
            data = json.loads(path.read_text(encoding='utf-8'))
        except json.JSONDecodeError as error:
            raise ValueError(f'{path}: not valid JSON ({error})') from error
        return cls.from_json(data, str(path))
