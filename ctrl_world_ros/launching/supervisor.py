"""Run processes side by side as one: prefixed output, forwarded signals, a common end.

What ``ros2 launch`` does for its processes, for users with only the PyPI wheels:

* every line a process prints (stdout and stderr) is printed as ``[name] line``;
* SIGINT and SIGTERM sent to the supervisor are forwarded, once each, to every process
  still running (each runs in a process group of its own, so a terminal's Ctrl-C reaches
  them through the supervisor only, never twice);
* a process that exits with status 0 just ends; one that fails (another status, or killed
  by a signal the supervisor did not forward) stops all the others;
* stopping is SIGINT, then SIGTERM after ``stop_timeout_s``, then SIGKILL after another
  ``stop_timeout_s`` (ros2 launch's escalation);
* the exit status is that of the first process that failed (a signal N as 128 + N), else 0:
  a shutdown by a forwarded SIGINT / SIGTERM whose processes all exit 0 is a clean one.
"""

from dataclasses import dataclass, field
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from typing import Dict, List, Mapping, Optional, Sequence, TextIO

STOP_TIMEOUT_S = 5.0
"""Wait after SIGINT before SIGTERM, and after SIGTERM before SIGKILL (as ros2 launch)."""
POLL_S = 0.05
"""Period of the supervisor's checks of its processes."""
FORWARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals the supervisor forwards to its processes."""


@dataclass(frozen=True)
class ProcessSpec:
    """One process to run.

    Attributes:
        name: the prefix of its output lines (unique among the processes).
        command: the program and its arguments.
        env: its environment (None: the supervisor's).

    """

    name: str
    command: Sequence[str]
    env: Optional[Mapping[str, str]] = None

    def __post_init__(self):
        """Refuse an empty name or command."""
        if not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f'a process name must be a word, got {self.name!r}')
        if not self.command:
            raise ValueError(f'process {self.name!r} has an empty command')


def exit_status(returncode: int) -> int:
    """Return a process's status as a shell reports it (killed by signal N: 128 + N)."""
    return 128 - returncode if returncode < 0 else returncode


@dataclass
class _Running:
    spec: ProcessSpec
    process: subprocess.Popen
    reader: threading.Thread
    reported: bool = False
    signals: List[int] = field(default_factory=list)


class Supervisor:
    """Runs :class:`ProcessSpec` processes together until they end (see the module docstring).

    Args:
        specs: the processes, started in this order.
        out: where the prefixed output and the supervisor's own lines go.
        stop_timeout_s: the escalation delay of a stop.

    """

    def __init__(self, specs: Sequence[ProcessSpec], out: TextIO = sys.stdout,
                 stop_timeout_s: float = STOP_TIMEOUT_S):
        """Check the names are unique; start nothing yet."""
        names = [spec.name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f'process names must be unique, got {names}')
        if not specs:
            raise ValueError('nothing to run: no processes')
        if not stop_timeout_s > 0:
            raise ValueError(f'stop_timeout_s must be > 0, got {stop_timeout_s!r}')
        self._specs = tuple(specs)
        self._out = out
        self._stop_timeout = stop_timeout_s
        self._write_lock = threading.Lock()
        self._wake = threading.Event()
        self._pending_signals: List[int] = []
        self._running: Dict[str, _Running] = {}

    # output

    def say(self, text: str) -> None:
        """Print one line of the supervisor's own, prefixed ``[launch]``."""
        self._write(f'[launch] {text}\n')

    def _write(self, text: str) -> None:
        with self._write_lock:
            try:
                self._out.write(text)
                self._out.flush()
            except (OSError, ValueError):
                pass  # a closed terminal must not stop the supervision

    def _relay(self, name: str, stream) -> None:
        """Copy a process's output to ``out``, each line prefixed (a reader thread)."""
        for line in iter(stream.readline, ''):
            self._write(f'[{name}] {line if line.endswith(chr(10)) else line + chr(10)}')
        stream.close()
        self._wake.set()

    # signals

    def _on_signal(self, signum: int, frame) -> None:
        self._pending_signals.append(signum)
        self._wake.set()

    def _forward(self, signum: int) -> None:
        name = signal.Signals(signum).name
        self._signal_all(signum)
        self.say(f'{name}: forwarded to {self._alive_names() or "no process"}')

    def _alive_names(self) -> List[str]:
        return [name for name, r in self._running.items() if r.process.poll() is None]

    # running

    def _start(self, spec: ProcessSpec) -> None:
        process = subprocess.Popen(
            list(spec.command), env=dict(spec.env) if spec.env is not None else None,
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, errors='replace', start_new_session=True)
        reader = threading.Thread(target=self._relay, args=(spec.name, process.stdout),
                                  name=f'relay_{spec.name}', daemon=True)
        self._running[spec.name] = _Running(spec, process, reader)
        reader.start()
        self.say(f'started {spec.name} (pid {process.pid}): {shlex.join(spec.command)}')

    def run(self) -> int:
        """Start every process, supervise them until all ended; return the exit status.

        Installs SIGINT / SIGTERM handlers while it runs (call it from the main thread).
        """
        previous = {signum: signal.signal(signum, self._on_signal)
                    for signum in FORWARDED_SIGNALS}
        try:
            return self._supervise()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    def _supervise(self) -> int:
        failure: Optional[int] = None
        stopping_since: Optional[float] = None
        escalated = 0
        try:
            for spec in self._specs:
                if self._pending_signals:
                    break  # a signal during the start-up: start no more
                self._start(spec)
        except OSError as error:
            self.say(f'cannot start {spec.name}: {error}; stopping the others')
            failure = 127
            stopping_since = self._stop_all()
        while True:
            while self._pending_signals:
                signum = self._pending_signals.pop(0)
                self._forward(signum)
                if stopping_since is None:
                    stopping_since = time.monotonic()
            for running in self._running.values():
                code = running.process.poll()
                if code is None or running.reported:
                    continue
                running.reader.join(timeout=2.0)  # its last lines come before the verdict
                running.reported = True
                status = exit_status(code)
                asked = bool(running.signals) and code in (0, -running.signals[-1])
                if code == 0 or (stopping_since is not None and asked):
                    self.say(f'{running.spec.name} exited (status {status})')
                    continue
                self.say(f'{running.spec.name} failed (status {status})'
                         + ('; stopping the others' if self._alive_names() else ''))
                if failure is None:
                    failure = status
                if stopping_since is None:
                    stopping_since = self._stop_all()
            if all(running.reported for running in self._running.values()):
                break  # not 'none alive': one that ended since its poll is reported first
            alive = self._alive_names()
            if stopping_since is not None and alive:
                waited = time.monotonic() - stopping_since
                if escalated == 0 and waited > self._stop_timeout:
                    self.say(f'{alive} still running {self._stop_timeout:g} s after the stop: '
                             'SIGTERM')
                    self._signal_all(signal.SIGTERM)
                    escalated = 1
                elif escalated == 1 and waited > 2 * self._stop_timeout:
                    self.say(f'{alive} still running after SIGTERM: SIGKILL')
                    self._signal_all(signal.SIGKILL)
                    escalated = 2
            self._wake.wait(POLL_S)
            self._wake.clear()
        return failure if failure is not None else 0

    def _stop_all(self) -> float:
        """Send SIGINT to every process still running; return when (monotonic time)."""
        self._signal_all(signal.SIGINT)
        return time.monotonic()

    def _signal_all(self, signum: int) -> None:
        for running in self._running.values():
            if running.process.poll() is None:
                running.signals.append(signum)
                try:
                    os.killpg(running.process.pid, signum)
                except ProcessLookupError:
                    pass
