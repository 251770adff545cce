"""A throttle for repeated warnings: each kind logged at most once per interval, none lost."""

import threading
import time
from typing import Callable, Dict, List

WARNING_INTERVAL_S = 1.0
"""Repeats of one kind of warning within this wall-clock interval are counted, not logged."""


class WarningThrottle:
    """Logs each kind of warning at most once per interval, counting the repeats.

    Nothing is lost: a repeat within the interval is counted and the count is logged with
    the next message of that kind, or by :meth:`flush` once the interval has passed.
    """

    def __init__(self, log: Callable[[str], None], interval_s: float = WARNING_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        """Log through ``log``; measure intervals with ``clock`` (seconds)."""
        self._log = log
        self._interval = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._kinds: Dict[str, List] = {}  # kind -> [last log time, repeats, last text]

    def warn(self, kind: str, text: str) -> None:
        """Log ``text`` now, or count it if ``kind`` was logged less than an interval ago."""
        now = self._clock()
        with self._lock:
            entry = self._kinds.get(kind)
            if entry is not None and now - entry[0] < self._interval:
                entry[1] += 1
                entry[2] = text
                return
            repeats = entry[1] if entry is not None else 0
            self._kinds[kind] = [now, 0, text]
        self._log(text + (f' ({repeats} more like this in the last '
                          f'{self._interval:g} s)' if repeats else ''))

    def flush(self, force: bool = False) -> None:
        """Log the counts of repeats whose interval has passed (all of them with ``force``)."""
        now = self._clock()
        pending = []
        with self._lock:
            for entry in self._kinds.values():
                if entry[1] and (force or now - entry[0] >= self._interval):
                    pending.append((entry[1], entry[2]))
                    entry[0], entry[1] = now, 0
        for repeats, text in pending:
            self._log(f'{repeats} more like this in the last {self._interval:g} s, the latest: '
                      f'{text}')
