"""Tests of keeping freed heap memory in the process (glibc only)."""

import json
import platform
import subprocess
import sys

import pytest

from ctrl_world_ros.rollout.cpu_allocator import keep_freed_memory, USER_VARIABLES

glibc = pytest.mark.skipif(platform.libc_ver()[0] != 'glibc',
                           reason='the thresholds are glibc malloc settings')

FAULTS = """
import json, resource, sys
import numpy as np
from ctrl_world_ros.rollout.cpu_allocator import keep_freed_memory

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [np.empty(20 * 1024 * 1024, np.uint8) for _ in range(4)]
    for block in blocks:
        block.fill(1)
    del blocks, block
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

kept = keep_freed_memory() if sys.argv[1] == 'keep' else False
print(json.dumps({'kept': kept, 'faults': [faults() for _ in range(3)]}))
"""
"""Fresh process: fill and free four 20 MB blocks three times, print the page faults.

Together the blocks are more than glibc keeps by default (twice its adapted mmap
threshold), as a chunk's working set is.
"""


def _faults(mode: str) -> dict:
    done = subprocess.run([sys.executable, '-c', FAULTS, mode], capture_output=True,
                          text=True, timeout=60, check=True)
    return json.loads(done.stdout)


@glibc
def test_freed_blocks_are_reused_without_faulting_them_in_again():
    kept = _faults('keep')
    assert kept['kept']
    first, *again = kept['faults']
    assert first > 0
    assert max(again) < first / 10
    default = _faults('default')['faults']
    assert min(default[1:]) > first / 2  # glibc's default gives them back each time


@glibc
@pytest.mark.parametrize('name', USER_VARIABLES)
def test_a_users_own_glibc_setting_wins(monkeypatch, name):
    monkeypatch.setenv(name, '131072')
    assert not keep_freed_memory()
