"""End a process at once, without the interpreter's module teardown (node and CLI mains)."""

import atexit
import os
import sys
from typing import NoReturn


def exit_now(code: int) -> NoReturn:
    """End the process with status ``code`` now, without the interpreter's module teardown.

    Call it once everything is closed. The ``atexit`` handlers run and the standard streams
    are flushed; the module teardown is skipped: with torch and MuJoCo loaded it took
    several seconds on the busy 2-core development machine, past the 2-s bound of a
    shutdown (``test/ros/test_shutdown.py`` measures the bound).
    """
    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
