"""Full ``ros2msg`` schema texts of installed ROS 2 message types, as rosbag2 writes them.

rosbag2 (Jazzy, ``LocalMessageDefinitionSource``) stores one text per message type: the
type's own ``.msg`` file verbatim, then for every dependency not yet included (sorted by
name, depth first) a newline, a line of 80 ``=``, a line ``MSG: pkg/Type`` and that
dependency's text, recursively. Dependencies are the non-primitive field types; a type
without a package is taken from the package of the file that names it.

The ``.msg`` files are looked up under ``<prefix>/share/<pkg>/msg/`` for every prefix in
``AMENT_PREFIX_PATH``, then ``sys.prefix`` (the ROS 2 PyPI wheels install them there).
The RIHS01 type hash comes from the ``<Type>.json`` type description next to the file.
"""

from dataclasses import dataclass
import json
import os
from pathlib import Path
import re
import sys
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from ctrl_world_ros.bag.errors import InvalidTypeNameError, MessageDefinitionNotFoundError

SCHEMA_ENCODING = 'ros2msg'
SEPARATOR = '=' * 80
PRIMITIVE_TYPES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))
MAX_DEPTH = 50

_TYPE_NAME = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(?:msg/)?([A-Za-z][A-Za-z0-9_]*)$')
_FIELD_TYPE = re.compile(r'^([A-Za-z0-9_/]+)')


@dataclass(frozen=True)
class MessageDefinition:
    """The full definition of one message type.

    Attributes:
        msg_type: canonical name, ``pkg/msg/Type``.
        encoding: schema encoding, always ``ros2msg``.
        text: the concatenated definition (the MCAP schema data, UTF-8).
        type_hash: RIHS01 type hash (``RIHS01_<64 hex>``), '' when no type description
            JSON was installed with the ``.msg`` file.
        dependencies: ``pkg/Type`` names of the included dependencies, in text order.

    """

    msg_type: str
    encoding: str
    text: str
    type_hash: str
    dependencies: Tuple[str, ...]

    def __post_init__(self):
        split_type_name(self.msg_type)
        if self.encoding != SCHEMA_ENCODING:
            raise ValueError(f'encoding must be {SCHEMA_ENCODING!r}, got {self.encoding!r}')
        if self.type_hash and not re.fullmatch(r'RIHS01_[0-9a-f]{64}', self.type_hash):
            raise ValueError(f'type_hash must be RIHS01_<64 hex> or empty, got {self.type_hash!r}')

    @property
    def data(self) -> bytes:
        """Return the schema text as UTF-8 bytes (MCAP schema data)."""
        return self.text.encode('utf-8')


def split_type_name(msg_type: str) -> Tuple[str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, Type)``."""
    match = _TYPE_NAME.match(msg_type) if isinstance(msg_type, str) else None
    if match is None:
        raise InvalidTypeNameError(
            f'message type must look like pkg/msg/Type (or pkg/Type), got {msg_type!r}')
    return match.group(1), match.group(2)


def canonical_type_name(msg_type: str) -> str:
    """Return ``pkg/msg/Type`` for ``pkg/msg/Type`` or ``pkg/Type``."""
    package, name = split_type_name(msg_type)
    return f'{package}/msg/{name}'


def default_prefixes() -> Tuple[Path, ...]:
    """Return the install prefixes searched for ``share/<pkg>/msg``, in search order.

    ``AMENT_PREFIX_PATH`` entries first, then ``sys.prefix``; duplicates removed.
    """
    entries = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    entries.append(sys.prefix)
    unique: List[Path] = []
    for entry in entries:
        path = Path(entry)
        if path not in unique:
            unique.append(path)
    return tuple(unique)


def parse_dependencies(text: str, package: str) -> Tuple[str, ...]:
    """Return the sorted ``pkg/Type`` names of the non-primitive field types in a .msg text.

    Field types without a package get ``package``; constants and comments are skipped.
    """
    dependencies = set()
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith('#'):
            continue
        match = _FIELD_TYPE.match(stripped)
        if match is None:
            continue
        field_type = match.group(1)
        if field_type in PRIMITIVE_TYPES:
            continue
        dependencies.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return tuple(sorted(dependencies))


class MessageDefinitionSource:
    """Finds ``.msg`` files of installed packages and builds full schema texts.

    Results are cached per instance (one source per writer), never globally.
    """

    def __init__(self, prefixes: Optional[Iterable[Path]] = None):
        """Search ``prefixes`` (default: ``default_prefixes()``) for ``share/<pkg>/msg``."""
        self._prefixes = tuple(Path(p) for p in prefixes) if prefixes is not None else (
            default_prefixes())
        self._texts: Dict[str, str] = {}
        self._definitions: Dict[str, MessageDefinition] = {}

    @property
    def prefixes(self) -> Tuple[Path, ...]:
        """Return the install prefixes searched, in order."""
        return self._prefixes

    def msg_path(self, msg_type: str) -> Path:
        """Return the path of the ``.msg`` file of ``msg_type``."""
        package, name = split_type_name(msg_type)
        candidates = [prefix / 'share' / package / 'msg' / f'{name}.msg'
                      for prefix in self._prefixes]
        for candidate in candidates:
            if candidate.is_file():
                return candidate
        searched = ', '.join(str(c) for c in candidates) or '(no prefixes)'
        raise MessageDefinitionNotFoundError(
            f'no .msg definition of {msg_type!r} found; searched {searched}. Install the '
            f'package {package!r} (e.g. the ros-jazzy-* wheel) or add its install prefix to '
            'AMENT_PREFIX_PATH')

    def msg_text(self, msg_type: str) -> str:
        """Return the text of the ``.msg`` file of ``msg_type``, verbatim."""
        key = canonical_type_name(msg_type)
        if key not in self._texts:
            self._texts[key] = self.msg_path(msg_type).read_text(encoding='utf-8')
        return self._texts[key]

    def type_hash(self, msg_type: str) -> str:
        """Return the RIHS01 hash of ``msg_type`` from its type description JSON, or ''."""
        key = canonical_type_name(msg_type)
        json_path = self.msg_path(msg_type).with_suffix('.json')
        if not json_path.is_file():
            return ''
        try:
            description = json.loads(json_path.read_text(encoding='utf-8'))
        except (OSError, ValueError):
            return ''
        for entry in description.get('type_hashes', ()):
            if entry.get('type_name') == key:
                return str(entry.get('hash_string', ''))
        return ''

    def definition(self, msg_type: str) -> MessageDefinition:
        """Return the full definition of ``msg_type`` (dependencies included)."""
        key = canonical_type_name(msg_type)
        if key not in self._definitions:
            included: List[str] = []
            text = self._full_text(key, seen=set(), included=included, depth=MAX_DEPTH,
                                   root=key)
            self._definitions[key] = MessageDefinition(
                msg_type=key, encoding=SCHEMA_ENCODING, text=text,
                type_hash=self.type_hash(key), dependencies=tuple(included))
        return self._definitions[key]

    def _full_text(self, msg_type: str, seen: set, included: List[str], depth: int,
                   root: str) -> str:
        if depth <= 0:
            raise MessageDefinitionNotFoundError(
                f'definition of {root!r} nests deeper than {MAX_DEPTH} levels')
        package, _ = split_type_name(msg_type)
        try:
            text = self.msg_text(msg_type)
        except MessageDefinitionNotFoundError as error:
            if msg_type == root:
                raise
            raise MessageDefinitionNotFoundError(
                f'{error} (needed by the definition of {root!r})') from None
        parts = [text]
        for dependency in parse_dependencies(text, package):
            if dependency in seen:
                continue
            seen.add(dependency)
            included.append(dependency)
            parts.append(f'\n{SEPARATOR}\nMSG: {dependency}\n')
            parts.append(self._full_text(dependency, seen, included, depth - 1, root))
        return ''.join(parts)


def get_message_definition(msg_type: str,
                           prefixes: Optional[Sequence[Path]] = None) -> MessageDefinition:
    """Return the full definition of ``msg_type`` (a fresh ``MessageDefinitionSource``)."""
    return MessageDefinitionSource(prefixes).definition(msg_type)
