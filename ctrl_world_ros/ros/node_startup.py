"""A node process: its parameters declared, its start-up, its spin until shutdown, its exit.

What the mains of the world-model, simulator robot and policy client nodes share: a
:class:`~ctrl_world_ros.ros.node_config.SetupError` or another exception at start-up is
logged as fatal and ends the process with status 1; SIGINT / SIGTERM, also during the
start-up, is a clean shutdown (status 0, as rclpy and rclcpp nodes exit); the process ends
without the interpreter's teardown (:func:`exit_process`).
"""

from contextlib import contextmanager
import sys
import traceback
from typing import Any, Callable, Iterator, NoReturn, Optional, Sequence, Tuple, Type

from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

from ctrl_world_ros.ros.node_config import SetupError
from ctrl_world_ros.ros.parameter_table import ParameterTable
from ctrl_world_ros.ros.process_exit import exit_now

SHUTDOWN_WAIT_S = 1.0
"""Wall-clock bound on the wait for the worker at shutdown: a job that does not stop
within it (one sampler step longer than this) is abandoned, the episode file closed, and
the process exits without it (:func:`exit_process`), so a signal ends the node within 2 s."""
SPIN_CHECK_S = 0.25
"""Longest wait of the executor before it checks again whether rclpy was shut down.

A signal that comes while the executor is being created can trigger rclpy's wake-up guard
condition before the executor has registered its own and shut the context down after the
executor checked it: ``executor.spin()`` then waits forever (seen on the busy development
machine). :func:`spin_until_shutdown` never waits longer than this.
"""


def declare_config(node: Node, config_class: Type[ParameterTable]) -> ParameterTable:
    """Declare one ROS parameter per field of ``config_class``; return the settings.

    Every parameter gets its field's description; those of ``config_class.DYNAMIC`` may
    change while the node runs, all others are read-only. Unknown parameter overrides are
    logged as a warning.

    Raises:
        SetupError: a parameter value is invalid (the message quotes it).

    """
    descriptions = config_class.parameter_descriptions()
    values = {}
    for name, default in config_class.parameter_defaults().items():
        choices = config_class.parameter_choices(name)
        descriptor = ParameterDescriptor(
            description=descriptions[name], read_only=name not in config_class.DYNAMIC,
            dynamic_typing=True,
            additional_constraints=f'one of {list(choices)}' if choices else '')
        values[name] = node.declare_parameter(name, default, descriptor).value
    # rclpy has no public accessor for the overrides given to the node; a typo in a
    # parameter name would otherwise be ignored without a word.
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    unknown = sorted(set(overrides) - set(values) - {'use_sim_time'})
    if unknown:
        node.get_logger().warning(f'ignoring unknown parameters {unknown} (see '
                                  f'msg_docs/{config_class.NODE_NAME}.md for the known ones)')
    try:
        return config_class.from_parameters(values)
    except ValueError as error:
        raise SetupError(str(error)) from None


def print_to_stderr(text: str) -> None:
    """Print a line to stderr, ignoring a closed stream (a launcher that died, a closed pipe)."""
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def run_guarded(function: Callable[..., int], *args: Any) -> int:
    """Return ``function(*args)``, or 1 after printing the traceback of what it raised.

    A node's ``main`` hands the status to :func:`exit_process` whatever happened.
    """
    try:
        return function(*args)
    except BaseException:  # noqa: B902 - reported, then the process ends with status 1
        try:
            traceback.print_exc()
        except (OSError, ValueError):
            pass
        return 1


def spin_until_shutdown(executor: Executor, context: Context,
                        done: Optional[Callable[[], bool]] = None) -> None:
    """Spin ``executor`` until ``context`` is shut down (or ``done()``), see SPIN_CHECK_S."""
    while context.ok() and not (done is not None and done()):
        executor.spin_once(timeout_sec=SPIN_CHECK_S)


def exit_process(code: int) -> NoReturn:
    """End the process with status ``code`` now, without the interpreter's teardown.

    Call it once everything is closed (the node destroyed, rclpy shut down, which also
    flushes the ROS log files); see :func:`ctrl_world_ros.ros.process_exit.exit_now`.
    Skipping the module teardown also skips the wait for a worker abandoned in a long step
    (:data:`SHUTDOWN_WAIT_S`).
    """
    exit_now(code)


def start_node(node_class: Callable[[], Node], node_name: str,
               executor_class: Callable[[], Executor]
               ) -> Tuple[Optional[Node], Optional[Executor], int]:
    """Construct a node and its executor after ``rclpy.init``; return (node, executor, 0).

    A :class:`SetupError` or another exception at start-up is logged as fatal (status
    1); SIGINT / SIGTERM during the start-up, until the executor holds the node, is a clean
    shutdown (status 0). Either way (None, None, status) is returned, the node (if made)
    destroyed and rclpy shut down.
    """
    node = None
    try:
        node = node_class()
        executor = executor_class()
        executor.add_node(node)
        return node, executor, 0
    except SetupError as error:
        rclpy.logging.get_logger(node_name).fatal(f'cannot start: {error}')
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as error:  # anything else at start-up: say what, exit non-zero
        code = 0
        if rclpy.ok():  # not a signal during the start-up (that is a clean shutdown)
            rclpy.logging.get_logger(node_name).fatal(
                f'cannot start: {type(error).__name__}: {error}')
            code = 1
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()
    return None, None, code


@contextmanager
def serving(node: Node, executor: Executor,
            shutdown_timeout_s: Optional[float] = None) -> Iterator[None]:
    """Spin ``node`` (on ``executor``, from start_node) in the block; then destroy it, shut down.

    SIGINT / SIGTERM in the block is a clean shutdown (the exception is swallowed); the
    node is destroyed, the executor shut down (waiting at most ``shutdown_timeout_s``; None:
    as long as it takes) and rclpy shut down whatever happened.
    """
    try:
        yield
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # rclpy raises RCLError (a RuntimeError) instead of ExternalShutdownException when
        # a signal shuts the context down while the executor builds its wait set.
        if node.context.ok():
            raise
    finally:
        node.destroy_node()
        executor.shutdown(timeout_sec=shutdown_timeout_s)
        rclpy.try_shutdown()


def run_node(node_class: Callable[[], Node], node_name: str,
             args: Optional[Sequence[str]] = None) -> int:
    """Run a robot node until SIGINT / SIGTERM; return 0, or 1 when it cannot start.

    SIGINT and SIGTERM are a clean shutdown (status 0, as rclpy and rclcpp nodes exit),
    also during start-up. A node's ``main`` hands the status to :func:`exit_process`.
    """
    rclpy.init(args=args)
    node, executor, code = start_node(node_class, node_name,
                                      lambda: MultiThreadedExecutor(num_threads=3))
    if node is None:
        return code
    with serving(node, executor, SHUTDOWN_WAIT_S):
        spin_until_shutdown(executor, node.context)
    return 0
