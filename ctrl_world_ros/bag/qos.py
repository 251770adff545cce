"""QoS profiles as rosbag2 (Jazzy, metadata version 9) records them per topic.

rosbag2 stores the publishers' offered QoS of a topic as a YAML sequence, one mapping per
publisher, in the MCAP channel metadata ``offered_qos_profiles`` (a YAML string) and in
the bag metadata. Each mapping has, in this order: ``history``, ``depth``,
``reliability``, ``durability``, ``deadline``, ``lifespan``, ``liveliness``,
``liveliness_lease_duration`` (durations as ``{sec, nsec}``) and
``avoid_ros_namespace_conventions``. Version 9 writes the policies as rmw's short names
(``keep_last``, ``best_effort``, ``transient_local``, ``automatic``, ...). A duration of
0 s 0 ns is rmw's "unspecified" (the default); ``INFINITE_NS`` is
``RMW_DURATION_INFINITE`` (9223372036 s 854775807 ns).
"""

from dataclasses import asdict, dataclass
from typing import Any, Dict, Mapping, Sequence, Tuple, Union

import yaml

from ctrl_world_ros.robot.actions import NS_PER_S

HISTORY_POLICIES = ('system_default', 'keep_last', 'keep_all', 'unknown')
RELIABILITY_POLICIES = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
DURABILITY_POLICIES = ('system_default', 'transient_local', 'volatile', 'unknown',
                       'best_available')
LIVELINESS_POLICIES = ('system_default', 'automatic', 'manual_by_topic', 'unknown',
                       'best_available')
INFINITE_NS = 2 ** 63 - 1
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
OUTPUT_QUEUE_MIN_DEPTH = 30
"""Least queue depth of a robot node's observation outputs (:func:`output_queue_depth`)."""


@dataclass(frozen=True)
class QosProfile:
    """One offered QoS profile (rmw policies by their short names).

    Attributes:
        history: 'keep_last', 'keep_all', 'system_default' or 'unknown'.
        depth: queue depth (messages), used with 'keep_last'.
        reliability: 'reliable', 'best_effort', 'system_default', ...
        durability: 'volatile', 'transient_local', 'system_default', ...
        deadline_ns: deadline in ns (0 = unspecified, ``INFINITE_NS`` = infinite).
        lifespan_ns: lifespan in ns (0 = unspecified).
        liveliness: 'automatic', 'manual_by_topic', 'system_default', ...
        liveliness_lease_duration_ns: lease duration in ns (0 = unspecified).
        avoid_ros_namespace_conventions: rmw flag, False for ROS topics.

    """

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = 0
    lifespan_ns: int = 0
    liveliness: str = 'system_default'
    liveliness_lease_duration_ns: int = 0
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self):
        for name, allowed in (('history', HISTORY_POLICIES),
                              ('reliability', RELIABILITY_POLICIES),
                              ('durability', DURABILITY_POLICIES),
                              ('liveliness', LIVELINESS_POLICIES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f'{name} must be one of {allowed}, got {getattr(self, name)!r}')
        if not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f'depth must be an int >= 0, got {self.depth!r}')
        for name in _DURATIONS:
            value = getattr(self, f'{name}_ns')
            if not isinstance(value, int) or not 0 <= value <= INFINITE_NS:
                raise ValueError(f'{name}_ns must be an int in [0, 2**63 - 1], got {value!r}')

    def to_rosbag2(self) -> Dict[str, Any]:
        """Return the mapping rosbag2 writes for this profile (keys in rosbag2's order)."""
        node: Dict[str, Any] = {
            'history': self.history,
            'depth': self.depth,
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': _duration(self.deadline_ns),
            'lifespan': _duration(self.lifespan_ns),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': _duration(self.liveliness_lease_duration_ns),
            'avoid_ros_namespace_conventions': self.avoid_ros_namespace_conventions,
        }
        return node

    @classmethod
    def from_rosbag2(cls, node: Mapping[str, Any]) -> 'QosProfile':
        """Build a profile from one rosbag2 version-9 mapping (the inverse of ``to_rosbag2``)."""
        try:
            return cls(
                history=str(node['history']),
                depth=int(node['depth']),
                reliability=str(node['reliability']),
                durability=str(node['durability']),
                deadline_ns=_nanoseconds(node['deadline']),
                lifespan_ns=_nanoseconds(node['lifespan']),
                liveliness=str(node['liveliness']),
                liveliness_lease_duration_ns=_nanoseconds(node['liveliness_lease_duration']),
                avoid_ros_namespace_conventions=bool(node['avoid_ros_namespace_conventions']))
        except (KeyError, TypeError) as error:
            raise ValueError(f'not a rosbag2 version-9 QoS mapping: {node!r} ({error})') from None

    def as_dict(self) -> Dict[str, Any]:
        """Return the fields as a plain dict."""
        return asdict(self)


def output_queue_depth(chunk_steps: int) -> int:
    """Return the depth a robot node's observation outputs offer: two chunks' steps, >= 30.

    The nodes publish them reliable, volatile, keep last this many
    (``ros/topic_qos.py``); an imagined twin (``rollout/replay.py``) records the same.
    """
    return max(2 * chunk_steps, OUTPUT_QUEUE_MIN_DEPTH)


def _duration(nanoseconds: int) -> Dict[str, int]:
    sec, nsec = divmod(nanoseconds, NS_PER_S)
    return {'sec': sec, 'nsec': nsec}


def _nanoseconds(node: Mapping[str, Any]) -> int:
    return min(int(node['sec']) * NS_PER_S + int(node['nsec']), INFINITE_NS)


def qos_preset(name: str) -> QosProfile:
    """Return a named profile: the rmw presets the ctrl_world_ros topics use.

    'sensor_data' (best effort, keep last 5), 'reliable' / 'default' (reliable, keep last
    10), 'transient_local' (reliable, transient local, keep last 1: latched topics such
    as the instruction), 'clock' (best effort, keep last 1), 'system_default'.
    """
    presets = {
        'sensor_data': QosProfile(depth=5, reliability='best_effort'),
        'reliable': QosProfile(),
        'default': QosProfile(),
        'transient_local': QosProfile(depth=1, durability='transient_local'),
        'clock': QosProfile(depth=1, reliability='best_effort'),
        'system_default': QosProfile(history='system_default', depth=0,
                                     reliability='system_default',
                                     durability='system_default'),
    }
    if name not in presets:
        raise ValueError(f'unknown QoS preset {name!r}; choose one of {tuple(presets)}')
    return presets[name]


QosLike = Union[str, QosProfile, Sequence[QosProfile]]


def resolve_qos(qos: QosLike) -> Tuple[QosProfile, ...]:
    """Return the offered profiles of a preset name, a profile or a sequence of profiles."""
    if isinstance(qos, str):
        return (qos_preset(qos),)
    if isinstance(qos, QosProfile):
        return (qos,)
    profiles = tuple(qos)
    if not all(isinstance(p, QosProfile) for p in profiles):
        raise TypeError(f'qos must be a preset name, a QosProfile or QosProfiles, got {qos!r}')
    return profiles


def offered_qos_profiles_yaml(profiles: Sequence[QosProfile]) -> str:
    """Return the ``offered_qos_profiles`` channel metadata string (a YAML sequence)."""
    if not profiles:
        return '[]'
    nodes = [profile.to_rosbag2() for profile in profiles]
    return yaml.safe_dump(nodes, sort_keys=False, default_flow_style=False).rstrip('\n')


def parse_offered_qos_profiles(text: str) -> Tuple[QosProfile, ...]:
    """Parse an ``offered_qos_profiles`` string of rosbag2 metadata version 9."""
    nodes = yaml.safe_load(text) if text else []
    if nodes is None:
        return ()
    if not isinstance(nodes, list):
        raise ValueError(f'offered_qos_profiles must be a YAML sequence, got {text!r}')
    return tuple(QosProfile.from_rosbag2(node) for node in nodes)
