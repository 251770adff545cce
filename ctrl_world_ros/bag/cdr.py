"""The exact extent of a CDR-serialized ROS 2 message, from its ``ros2msg`` schema text.

Why: ``rclpy.serialization.serialize_message`` (Jazzy, Fast DDS) returns a buffer as long
as rmw's size *estimate*, which counts alignment padding for empty sequences; the bytes
past the message are padding or uninitialised memory (e.g. 4 for a JointState with an
empty ``effort``, 8 per trajectory point with empty ``velocities`` and
``accelerations``), and alignment padding inside the message is not initialised either.
rosbags rejects messages with more than 3 trailing bytes, and the garbage makes equal
messages differ byte-wise, so the writer stores raw messages canonically: cut to their
exact length, padding zeroed. Walking the buffer also checks that it fits the type.

Layout: plain CDR (XCDR1) after the 4-byte encapsulation header (``00 01`` little
endian, ``00 00`` big endian); primitives aligned to their size relative to the byte
after the header; strings and sequences a uint32 count first; strings include their NUL;
fixed arrays have no count; an empty message is one uint8.
"""

from dataclasses import dataclass
import re
import struct
from typing import Dict, List, Optional, Tuple

from ctrl_world_ros.bag.errors import BagError
from ctrl_world_ros.bag.msg_definitions import SEPARATOR, split_type_name

PRIMITIVE_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2,
                   'uint16': 2, 'int32': 4, 'uint32': 4, 'int64': 8, 'uint64': 8,
                   'float32': 4, 'float64': 8}
SEQUENCE = -1
_ARRAY = re.compile(r'^(?P<base>[^\[]+)(?:\[(?P<bound><=)?(?P<size>\d*)\])?$')
_CDR_KINDS = {b'\x00\x00': False, b'\x00\x01': True}  # header -> little endian


class CdrLayoutError(BagError, ValueError):
    """A buffer does not hold a message of the expected type, or the type is unsupported."""


@dataclass(frozen=True)
class CdrField:
    """One field of a message type.

    Attributes:
        value_type: a primitive name, 'string', or a message type 'pkg/Type'.
        array: None for a single value, ``SEQUENCE`` for a (bounded) sequence, or the
            length of a fixed array.

    """

    value_type: str
    array: Optional[int]


def parse_fields(text: str, package: str) -> Tuple[CdrField, ...]:
    """Return the fields (constants skipped) of one ``.msg`` text of ``package``."""
    fields = []
    for line in text.splitlines():
        code = line.split('#', 1)[0].strip()
        tokens = code.split()
        if len(tokens) < 2:
            continue
        rest = code[len(tokens[0]):].strip()
        if '=' in rest and ' ' not in rest.split('=', 1)[0].strip():
            continue  # a constant: NAME=value
        match = _ARRAY.match(tokens[0])
        if match is None:
            raise CdrLayoutError(f'cannot parse field type {tokens[0]!r}')
        base = match.group('base').split('<=', 1)[0]  # bounded strings: string<=N
        array: Optional[int] = None
        if '[' in tokens[0]:
            array = int(match.group('size')) if match.group('size') and not match.group(
                'bound') else SEQUENCE
        if base == 'wstring':
            raise CdrLayoutError('wstring fields are not supported')
        if base not in PRIMITIVE_SIZES and base != 'string':
            pkg, name = split_type_name(base if '/' in base else f'{package}/{base}')
            base = f'{pkg}/{name}'
        fields.append(CdrField(base, array))
    return tuple(fields)


def parse_schema(msg_type: str, schema_text: str) -> Dict[str, Tuple[CdrField, ...]]:
    """Return 'pkg/Type' -> fields for the root type and every dependency of a schema."""
    package, name = split_type_name(msg_type)
    sections = schema_text.split('\n' + SEPARATOR + '\n')
    types = {f'{package}/{name}': parse_fields(sections[0], package)}
    for section in sections[1:]:
        header, _, body = section.partition('\n')
        if not header.startswith('MSG: '):
            raise CdrLayoutError(f'unexpected schema section header {header!r}')
        dep_package, dep_name = split_type_name(header[len('MSG: '):].strip())
        types[f'{dep_package}/{dep_name}'] = parse_fields(body, dep_package)
    return types


class CdrSizer:
    """Measures (and canonicalises) serialized messages of one type."""

    def __init__(self, msg_type: str, schema_text: str):
        """Parse the ``ros2msg`` schema text of ``msg_type``."""
        package, name = split_type_name(msg_type)
        self._root = f'{package}/{name}'
        self._types = parse_schema(msg_type, schema_text)
        missing = {f.value_type for fields in self._types.values() for f in fields
                   if f.value_type not in PRIMITIVE_SIZES and f.value_type != 'string'
                   and f.value_type not in self._types}
        if missing:
            raise CdrLayoutError(f'schema of {msg_type} lacks definitions of {sorted(missing)}')

    def length(self, data: bytes) -> int:
        """Return the bytes of ``data`` that the message occupies (4-byte header included)."""
        return 4 + self._walk(data).message(self._root, 0)

    def canonical(self, data: bytes) -> bytes:
        """Return the message alone: slack past its end cut, alignment padding zeroed."""
        walker = self._walk(data)
        end = walker.message(self._root, 0)
        body = memoryview(data)[4:4 + end]
        if not any(body[start:stop] != bytes(stop - start) for start, stop in walker.gaps):
            return bytes(data[:4 + end])
        padded = bytearray(body)
        for start, stop in walker.gaps:
            padded[start:stop] = bytes(stop - start)
        return bytes(data[:4]) + bytes(padded)

    def _walk(self, data: bytes) -> '_Walker':
        buffer = memoryview(data)
        header = bytes(buffer[:4])
        if len(header) < 4 or header[:2] not in _CDR_KINDS:
            raise CdrLayoutError(f'not a plain CDR encapsulation header: {header!r}')
        return _Walker(self._types, buffer[4:], _CDR_KINDS[header[:2]])


class _Walker:
    def __init__(self, types: Dict[str, Tuple[CdrField, ...]], body: memoryview,
                 little: bool):
        self._types = types
        self._body = body
        self._count = struct.Struct('<I' if little else '>I')
        self.gaps: List[Tuple[int, int]] = []

    def _aligned(self, position: int, size: int) -> int:
        aligned = _align(position, size)
        if aligned > position:
            self.gaps.append((position, self._need(aligned)))
        return aligned

    def _need(self, position: int) -> int:
        if position > len(self._body):
            raise CdrLayoutError(
                f'message needs {position} bytes after the header, the buffer has '
                f'{len(self._body)}: not a message of the registered type')
        return position

    def _uint32(self, position: int) -> Tuple[int, int]:
        position = self._aligned(position, 4)
        self._need(position + 4)
        return self._count.unpack_from(self._body, position)[0], position + 4

    def message(self, msg_type: str, position: int) -> int:
        fields = self._types[msg_type]
        if not fields:
            return self._need(position + 1)
        for item in fields:
            if item.array is None:
                position = self._values(item.value_type, 1, position)
            else:
                count = item.array
                if count == SEQUENCE:
                    count, position = self._uint32(position)
                position = self._values(item.value_type, count, position)
        return position

    def _values(self, value_type: str, count: int, position: int) -> int:
        size = PRIMITIVE_SIZES.get(value_type)
        if size is not None:
            if count:
                position = self._need(self._aligned(position, size) + size * count)
            return position
        for _ in range(count):
            if value_type == 'string':
                length, position = self._uint32(position)
                position = self._need(position + length)
            else:
                position = self.message(value_type, position)
        return position


def _align(position: int, size: int) -> int:
    return (position + size - 1) // size * size
