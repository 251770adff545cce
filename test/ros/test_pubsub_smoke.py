"""A real publisher process and a real subscriber process talk over loopback only."""

import json
from pathlib import Path
import signal
import subprocess
import sys

import pytest

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
SHM_PROFILE = REPO_ROOT / 'config' / 'fastdds_shm.xml'


def _talk(env: dict, count: int = 20, payload_bytes: int = 0) -> tuple:
    command = [sys.executable, str(HERE / 'smoke_talker.py'), '--payload-bytes',
               str(payload_bytes)]
    talker = subprocess.Popen(command, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        listener = subprocess.run(
            [sys.executable, str(HERE / 'smoke_listener.py'), '--count', str(count)],
            env=env, capture_output=True, text=True, timeout=60)
    finally:
        talker.send_signal(signal.SIGINT)
        try:
            talker_rc = talker.wait(timeout=15)
        except subprocess.TimeoutExpired:
            talker.kill()
            talker.wait()
            raise AssertionError('the talker did not shut down within 15 s of SIGINT')
    talker_log = talker.stdout.read()
    assert listener.returncode == 0, (
        f'listener got too few messages:\n{listener.stdout}\n{listener.stderr}\n'
        f'talker:\n{talker_log}')
    assert talker_rc == 0, f'talker exited with {talker_rc} on SIGINT:\n{talker_log}'
    return json.loads(listener.stdout.strip().splitlines()[-1])['received'], talker_log


def _assert_in_order(received: list, count: int):
    assert len(received) >= count
    numbers = [number for number, _ in received]
    assert all(b == a + 1 for a, b in zip(numbers, numbers[1:])), numbers


@pytest.mark.ros
def test_messages_cross_processes_on_loopback(ros_env):
    assert ros_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    received, _ = _talk(ros_env)
    _assert_in_order(received, 20)


@pytest.mark.ros
def test_shipped_shared_memory_profile_carries_720p_sized_messages(ros_env):
    # Fast DDS 2.x (ROS 2 Jazzy) reads FASTRTPS_DEFAULT_PROFILES_FILE.
    env = dict(ros_env, FASTRTPS_DEFAULT_PROFILES_FILE=str(SHM_PROFILE))
    payload = 1280 * 720 * 4  # one bgra8 720p image
    received, talker_log = _talk(env, count=10, payload_bytes=payload)
    assert 'XMLPARSER' not in talker_log, f'the profile did not parse:\n{talker_log}'
    _assert_in_order(received, 10)
    assert all(size > payload for _, size in received)
