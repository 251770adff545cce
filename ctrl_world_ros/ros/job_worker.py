"""One thread that runs a node's jobs one at a time, in the order they come.

:class:`JobWorker` is the robot nodes' worker (``ros.robot_interface.RobotNode``): every
episode start and every chunk runs in it, so that what a job builds (a simulator's OpenGL
context, say) lives in one thread. :meth:`JobWorker.submit` queues a job,
:meth:`JobWorker.call` runs one and waits for its result; :meth:`JobWorker.stop` lets the
job in progress finish and ends the thread. Plain Python (no rclpy).
"""

from dataclasses import dataclass, field
import queue
import threading
from typing import Any, Callable, Optional


@dataclass
class _WorkItem:
    """A function for the worker thread, and its outcome."""

    function: Callable[[], Any]
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: Optional[BaseException] = None


class JobWorker:
    """Runs queued jobs one at a time in one (non-daemon) thread.

    Args:
        name: the thread's name.
        job_done: called in the thread after every job (also one that raised), before
            whoever waits for the job is woken.
        stopped: called in the thread as its last act.

    """

    def __init__(self, name: str, job_done: Callable[[], None],
                 stopped: Callable[[], None]) -> None:
        """Create the thread (not started) and its job queue."""
        self._jobs: 'queue.Queue[Optional[_WorkItem]]' = queue.Queue()
        self._job_done = job_done
        self._stopped = stopped
        self._thread = threading.Thread(target=self._work, name=name, daemon=False)

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    @property
    def alive(self) -> bool:
        """Return True while the thread runs (False before :meth:`start`)."""
        return self._thread.is_alive()

    def submit(self, function: Callable[[], Any]) -> None:
        """Queue ``function``; its result is dropped (an exception it raises too)."""
        self._jobs.put(_WorkItem(function))

    def call(self, function: Callable[[], Any]) -> Any:
        """Run ``function`` in the thread and return its result (or raise its exception).

        Raises:
            RuntimeError: the thread ended before the job was done.

        """
        item = _WorkItem(function)
        self._jobs.put(item)
        while not item.done.wait(timeout=0.1):
            if not self._thread.is_alive():
                raise RuntimeError('the node is shutting down')
        if item.error is not None:
            raise item.error
        return item.result

    def stop(self, timeout_s: float) -> bool:
        """End the thread after the job in progress; wait up to ``timeout_s``.

        Returns:
            False when the thread is still busy after ``timeout_s`` (it is abandoned).

        """
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join(timeout=timeout_s)
        return not self._thread.is_alive()

    def _work(self) -> None:
        """Run the queued jobs one at a time until :meth:`stop` (the thread)."""
        try:
            while True:
                item = self._jobs.get()
                if item is None:
                    return
                try:
                    item.result = item.function()
                except Exception as error:  # handed to whoever waits for the item
                    item.error = error
                finally:
                    self._job_done()
                    item.done.set()
        finally:
            self._stopped()
