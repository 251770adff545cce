"""The QoS profiles of the robot and policy nodes' topics, and the type names they record."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def output_qos(depth: int) -> QoSProfile:
    """Return the QoS of the observation outputs: reliable, volatile, keep last ``depth``.

    ``depth`` is ``ctrl_world_ros.bag.qos.output_queue_depth(chunk_steps)``.

    A reliable publisher serves best-effort (sensor-data) subscribers and reliable ones.
    """
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def command_qos() -> QoSProfile:
    """Return the QoS of the command inputs: reliable, volatile, keep all.

    Keep all: the middleware never drops a command the node has not read yet (a reliable
    publisher of keep-last depth N can still overwrite its own unsent ones).
    """
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Return the QoS of latched topics: reliable, transient local, keep last 1."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def message_type_name(msg_type: type) -> str:
    """Return 'pkg/msg/Type' of a ROS message class (e.g. 'std_msgs/msg/String')."""
    return f'{msg_type.__module__.split(".")[0]}/msg/{msg_type.__name__}'
