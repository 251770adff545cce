"""Full ros2msg schema texts built from the installed .msg files."""

import sys

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
import pytest
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.errors import InvalidTypeNameError, MessageDefinitionNotFoundError
from ctrl_world_ros.bag.msg_definitions import (
    canonical_type_name, default_prefixes, get_message_definition, MessageDefinitionSource,
    parse_dependencies, SEPARATOR)

DEFAULT_TYPES = sorted({spec.msg_type for spec in T.default_topics()})


def _sections(text):
    """Split a full text into [(name or None, body)] at the rosbag2 separators."""
    parts = text.split('\n' + SEPARATOR + '\n')
    sections = [(None, parts[0])]
    for part in parts[1:]:
        header, body = part.split('\n', 1)
        assert header.startswith('MSG: ')
        sections.append((header[len('MSG: '):], body))
    return sections


def test_image_text_is_the_msg_file_then_each_dependency_in_rosbag2_layout():
    source = MessageDefinitionSource()
    definition = source.definition('sensor_msgs/msg/Image')
    sections = _sections(definition.text)
    assert [name for name, _ in sections] == [None, 'std_msgs/Header', 'builtin_interfaces/Time']
    assert sections[0][1] == source.msg_path('sensor_msgs/msg/Image').read_text()
    assert sections[1][1] == source.msg_path('std_msgs/msg/Header').read_text()
    assert sections[2][1] == source.msg_path('builtin_interfaces/msg/Time').read_text()
    assert len(SEPARATOR) == 80 and set(SEPARATOR) == {'='}
    assert definition.dependencies == ('std_msgs/Header', 'builtin_interfaces/Time')
    assert definition.encoding == 'ros2msg'
    assert definition.data == definition.text.encode('utf-8')


def test_dependencies_are_sorted_depth_first_and_included_once():
    camera_info = get_message_definition('sensor_msgs/msg/CameraInfo')
    # 'RegionOfInterest' has no package in CameraInfo.msg: it is taken from sensor_msgs.
    assert [n for n, _ in _sections(camera_info.text)][1:] == [
        'sensor_msgs/RegionOfInterest', 'std_msgs/Header', 'builtin_interfaces/Time']
    pose = get_message_definition('geometry_msgs/msg/PoseStamped')
    assert pose.dependencies == ('geometry_msgs/Pose', 'geometry_msgs/Point',
                                 'geometry_msgs/Quaternion', 'std_msgs/Header',
                                 'builtin_interfaces/Time')
    assert pose.text.count('MSG: ') == 5
    trajectory = get_message_definition('trajectory_msgs/msg/JointTrajectory')
    assert trajectory.text.count('MSG: builtin_interfaces/Time\n') == 1
    assert 'MSG: builtin_interfaces/Duration\n' in trajectory.text


@pytest.mark.parametrize('msg_type', DEFAULT_TYPES)
def test_type_hash_matches_an_independent_rihs01_of_the_text(msg_type):
    definition = get_message_definition(msg_type)
    assert definition.type_hash.startswith('RIHS01_') and len(definition.type_hash) == 71
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(definition.text, msg_type))
    assert store.hash_rihs01(msg_type) == definition.type_hash
    assert get_typestore(Stores.ROS2_JAZZY).hash_rihs01(msg_type) == definition.type_hash


@pytest.mark.parametrize('msg_type', DEFAULT_TYPES)
def test_mcap_ros2_builds_codecs_from_every_default_type(msg_type):
    definition = get_message_definition(msg_type)
    encoder = serialize_dynamic(msg_type, definition.text)[msg_type]
    decoder = generate_dynamic(msg_type, definition.text)[msg_type]
    decoded = decoder(encoder({}))
    assert type(decoded).__name__.endswith(msg_type.split('/')[-1])


def test_short_type_names_are_accepted_and_canonicalised():
    assert canonical_type_name('std_msgs/String') == 'std_msgs/msg/String'
    assert get_message_definition('std_msgs/String').msg_type == 'std_msgs/msg/String'
    for bad in ('String', 'std_msgs/srv/Trigger', 'std_msgs//String', '/std_msgs/String', 7):
        with pytest.raises(InvalidTypeNameError):
            canonical_type_name(bad)


def test_unknown_type_names_the_type_and_the_searched_paths(tmp_path):
    source = MessageDefinitionSource([tmp_path])
    with pytest.raises(MessageDefinitionNotFoundError) as error:
        source.definition('nosuch_msgs/msg/Thing')
    text = str(error.value)
    assert "'nosuch_msgs/msg/Thing'" in text
    assert str(tmp_path / 'share' / 'nosuch_msgs' / 'msg' / 'Thing.msg') in text


def test_a_missing_dependency_names_the_root_type(tmp_path):
    folder = tmp_path / 'share' / 'fake_msgs' / 'msg'
    folder.mkdir(parents=True)
    (folder / 'Thing.msg').write_text('other_msgs/Missing part\nint32 x\n')
    with pytest.raises(MessageDefinitionNotFoundError) as error:
        MessageDefinitionSource([tmp_path]).definition('fake_msgs/msg/Thing')
    assert "'other_msgs/Missing'" in str(error.value)
    assert "needed by the definition of 'fake_msgs/msg/Thing'" in str(error.value)


def test_ament_prefix_path_comes_before_sys_prefix(tmp_path, monkeypatch):
    folder = tmp_path / 'share' / 'std_msgs' / 'msg'
    folder.mkdir(parents=True)
    (folder / 'String.msg').write_text('string data  # overridden\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    prefixes = default_prefixes()
    assert prefixes[0] == tmp_path and prefixes[-1].resolve() == type(tmp_path)(
        sys.prefix).resolve()
    definition = get_message_definition('std_msgs/msg/String')
    assert definition.text == 'string data  # overridden\n'
    assert definition.type_hash == ''  # no type description JSON beside the override


def test_parse_dependencies_skips_primitives_constants_comments_and_bounds():
    text = '\n'.join([
        '# geometry_msgs/Point in a comment',
        'uint8 MODE_A=1',
        'string<=10 short_name',
        'float64[9] k',
        'Header header',
        '  geometry_msgs/Point[] points  # trailing comment',
        'builtin_interfaces/Time[<=3] stamps',
        'wstring w',
        '',
    ])
    assert parse_dependencies(text, 'my_msgs') == (
        'builtin_interfaces/Time', 'geometry_msgs/Point', 'my_msgs/Header')
