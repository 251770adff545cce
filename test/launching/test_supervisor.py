"""The process supervisor of ``ctrl-world launch``, on plain child processes (no ROS).

The supervisor runs in a process of its own (``supervise.py``) so that it can take
signals as a terminal sends them: to its whole process group.
"""

import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from ctrl_world_ros.launching.supervisor import exit_status, ProcessSpec, Supervisor

HERE = Path(__file__).resolve().parent
TIMEOUT = 60.0


class Supervised:
    """``supervise.py`` in its own process group; its output collected line by line."""

    def __init__(self, *children: str, stop_timeout: float = 1.0):
        """Start the supervisor of ``children`` (child_process.py command lines)."""
        self.process = subprocess.Popen(
            [sys.executable, str(HERE / 'supervise.py'), str(stop_timeout), *children],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True)
        self.lines = []
        self._condition = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            with self._condition:
                self.lines.append(line.rstrip('\n'))
                self._condition.notify_all()

    def wait_for(self, pattern: str, timeout: float = TIMEOUT) -> re.Match:
        """Wait for an output line matching ``pattern``; return the match."""
        deadline = time.monotonic() + timeout
        with self._condition:
            while True:
                for line in self.lines:
                    match = re.search(pattern, line)
                    if match:
                        return match
                left = deadline - time.monotonic()
                assert left > 0, f'no line matching {pattern!r} in:\n' + '\n'.join(self.lines)
                self._condition.wait(timeout=min(left, 0.5))

    def finish(self, timeout: float = TIMEOUT) -> int:
        """Wait for the supervisor to end; return its exit status."""
        try:
            code = self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            raise AssertionError('the supervisor did not end:\n' + '\n'.join(self.lines))
        self._reader.join(timeout=10)
        return code

    def output(self) -> str:
        """Return everything printed so far."""
        with self._condition:
            return '\n'.join(self.lines)


def test_output_is_prefixed_and_a_clean_exit_leaves_the_others_running():
    run = Supervised('quick --exit 0', 'waiting')
    run.wait_for(r'^\[waiting\] waiting ready$')
    run.wait_for(r'^\[launch\] quick exited \(status 0\)$')
    assert run.process.poll() is None  # the other one goes on
    assert '[quick] quick error output' in run.output()  # stderr too
    os.killpg(run.process.pid, signal.SIGTERM)
    assert run.finish() == 0
    assert '[waiting] waiting got SIGTERM' in run.output()
    assert '[waiting] waiting signals 1 (no newline)' in run.output()  # partial last line


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_terminal_s_signal_reaches_each_process_once_and_all_stop(signum):
    run = Supervised('robot', 'client', stop_timeout=10.0)  # no escalation under load
    for name in ('robot', 'client'):
        run.wait_for(rf'^\[{name}\] {name} ready$')
    pids = [int(run.wait_for(rf'^\[launch\] started {name} \(pid (\d+)\)').group(1))
            for name in ('robot', 'client')]
    started = time.monotonic()
    os.killpg(run.process.pid, signum)  # as a terminal's Ctrl-C: the whole group
    assert run.finish() == 0, run.output()
    elapsed = time.monotonic() - started
    name = signal.Signals(signum).name
    for child in ('robot', 'client'):
        assert f'[{child}] {child} got {name}' in run.output()
        assert f'[{child}] {child} signals 1 (no newline)' in run.output()
    assert f'[launch] {name}: forwarded to' in run.output()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # reaped: gone
    assert elapsed < 5.0, elapsed


def test_one_failure_stops_the_others_and_gives_its_status():
    run = Supervised('robot', 'client --exit 3 --after 0.5')
    assert run.finish() == 3, run.output()
    output = run.output()
    assert '[launch] client failed (status 3); stopping the others' in output
    assert '[robot] robot got SIGINT' in output
    assert '[launch] robot exited (status 0)' in output


def test_a_process_killed_by_a_signal_fails_with_128_plus_the_signal():
    run = Supervised('robot', 'client --exit -9 --after 0.5')
    assert run.finish() == 128 + 9, run.output()
    assert '[launch] client failed (status 137)' in run.output()


def test_a_process_that_ignores_sigint_gets_sigterm_then_sigkill():
    run = Supervised('polite --ignore-sigint', 'stubborn --stubborn', 'failing --exit 2',
                     stop_timeout=1.0)
    assert run.finish() == 2, run.output()
    output = run.output()
    assert '[polite] polite got SIGINT' in output and '[polite] polite got SIGTERM' in output
    assert 'SIGKILL' in output and '[launch] stubborn exited (status 137)' in output


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match='a word'):
        ProcessSpec('two words', ['true'])
    with pytest.raises(ValueError, match='empty command'):
        ProcessSpec('x', [])
    with pytest.raises(ValueError, match='unique'):
        Supervisor([ProcessSpec('x', ['true']), ProcessSpec('x', ['true'])])
    with pytest.raises(ValueError, match='no processes'):
        Supervisor([])
    assert exit_status(-15) == 143 and exit_status(4) == 4
