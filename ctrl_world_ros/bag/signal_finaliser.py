"""Close an episode file on SIGINT / SIGTERM in a plain-Python recorder.

:func:`install_signal_finaliser` installs a :class:`SignalFinaliser` for an
:class:`~ctrl_world_ros.bag.episode_writer.EpisodeWriter`; a signal that arrives while the
main thread is inside the writer is deferred until it leaves (the writer's lock).
"""

import signal
import threading
from typing import Any, Dict, Iterable

from ctrl_world_ros.bag.episode_writer import EpisodeWriter


class SignalFinaliser:
    """Closes an ``EpisodeWriter`` on SIGINT / SIGTERM, then hands the signal on.

    After closing, the previously installed handler runs (SIGINT: Python's default raises
    KeyboardInterrupt); a default-action signal raises ``SystemExit(128 + signum)``, an
    ignored one is dropped. A signal that interrupts a ``write`` in the same thread is
    handled when that write returns, so the chunk being built is never torn.
    """

    def __init__(self, writer: EpisodeWriter,
                 signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)):
        """Install the handlers (main thread only, as Python requires)."""
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError('signal handlers can only be installed from the main thread')
        self._writer = writer
        self._previous: Dict[int, Any] = {}
        for signum in signals:
            self._previous[signum] = signal.signal(signum, self._handle)

    @property
    def installed(self) -> bool:
        """Return True while the handlers are installed."""
        return bool(self._previous)

    def uninstall(self) -> None:
        """Restore the previous handlers (idempotent)."""
        previous, self._previous = self._previous, {}
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)

    def finalise(self, signum: int, frame: Any) -> None:
        """Close the writer, restore the handlers and pass the signal on."""
        previous = self._previous.get(signum, signal.SIG_DFL)
        try:
            self._writer.close()
        finally:
            self.uninstall()
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise SystemExit(128 + int(signum))

    def _handle(self, signum: int, frame: Any) -> None:
        if not self._writer._signal_arrived(self, signum):
            self.finalise(signum, frame)

    def __enter__(self) -> 'SignalFinaliser':
        """Return self."""
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        """Restore the previous handlers."""
        self.uninstall()


def install_signal_finaliser(writer: EpisodeWriter,
                             signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)
                             ) -> SignalFinaliser:
    """Close ``writer`` when one of ``signals`` arrives (see ``SignalFinaliser``)."""
    return SignalFinaliser(writer, signals)
