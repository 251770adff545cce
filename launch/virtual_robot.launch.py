"""The virtual robot: a robot node and, optionally, a policy client driving it.

For a full ROS 2 Jazzy install (``launch`` and ``launch_ros``)::

    ros2 launch ctrl_world_ros virtual_robot.launch.py            # the imagined robot alone
    ros2 launch ctrl_world_ros virtual_robot.launch.py robot:=sim policy:=scripted:picker_expert

``robot:=imagined`` starts ``world_model_node`` (the world model imagines the
observations), ``robot:=sim`` starts ``sim_robot_node`` (the reference simulator); both
have the same topics, so the client differs only by the remapping of its reset service.
A non-empty ``policy`` starts ``policy_client_node`` on the chosen robot. If the robot
node exits, or the client fails, everything is shut down. Users with only the PyPI
wheels run the same processes with ``ctrl-world launch`` (same argument names;
``ctrl_world_ros/ros/virtual_robot.py``). Arguments and behaviour:
``msg_docs/launch.md``. ``test/launch/test_launch_file.py`` checks statically that every
executable, parameters file and parameter named here exists.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import (
    AndSubstitution, EqualsSubstitution, LaunchConfiguration, NotEqualsSubstitution,
    PathJoinSubstitution)
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'ctrl_world_ros'
CLIENT_RESET_SERVICE = '/world_model_node/reset'


def _config(name):
    return PathJoinSubstitution([FindPackageShare(PACKAGE), 'config', name])


def _robot_is(robot):
    return IfCondition(EqualsSubstitution(LaunchConfiguration('robot'), robot))


def _shutdown_on_exit(node, only_on_failure):
    """Shut the launch down when ``node`` exits (or only when it fails)."""
    def on_exit(event, context):
        if only_on_failure and event.returncode == 0:
            return []
        return [EmitEvent(event=Shutdown(
            reason=f'{event.action.name} exited with status {event.returncode}'))]

    return RegisterEventHandler(OnProcessExit(target_action=node, on_exit=on_exit))


def _client(robot, reset_service):
    """Return the policy client of ``robot`` (started when policy is not '').

    The world model takes the instruction as an input (the client publishes it); the
    simulator publishes its task's instruction itself.
    """
    remappings = [] if reset_service == CLIENT_RESET_SERVICE else [
        (CLIENT_RESET_SERVICE, reset_service)]
    instruction = LaunchConfiguration('instruction')
    publish = (ParameterValue(NotEqualsSubstitution(instruction, ''), value_type=bool)
               if robot == 'imagined' else False)
    return Node(
        package=PACKAGE, executable='policy_client_node', name='policy_client_node',
        output='screen', emulate_tty=True,
        parameters=[LaunchConfiguration('client_params_file'), {
            'policy': ParameterValue(LaunchConfiguration('policy'), value_type=str),
            'max_steps': ParameterValue(LaunchConfiguration('max_steps'), value_type=int),
            'instruction': ParameterValue(instruction, value_type=str),
            'publish_instruction': publish,
            'use_sim_time': True}],
        remappings=remappings,
        condition=IfCondition(AndSubstitution(
            NotEqualsSubstitution(LaunchConfiguration('policy'), ''),
            EqualsSubstitution(LaunchConfiguration('robot'), robot))))


def generate_launch_description():
    """Return the launch description of the virtual robot (see the module docstring)."""
    record_folder = ParameterValue(LaunchConfiguration('record_folder'), value_type=str)
    world_model = Node(
        package=PACKAGE, executable='world_model_node', name='world_model_node',
        output='screen', emulate_tty=True,
        parameters=[LaunchConfiguration('world_model_params_file'), {
            'model': ParameterValue(LaunchConfiguration('model'), value_type=str),
            'record_folder': record_folder}],
        condition=_robot_is('imagined'))
    sim = Node(
        package=PACKAGE, executable='sim_robot_node', name='sim_robot_node',
        output='screen', emulate_tty=True,
        parameters=[LaunchConfiguration('sim_params_file'), {
            'task': ParameterValue(LaunchConfiguration('task'), value_type=str),
            'record_folder': record_folder}],
        condition=_robot_is('sim'))
    imagined_client = _client('imagined', '/world_model_node/reset')
    sim_client = _client('sim', '/sim_robot_node/reset')
    return LaunchDescription([
        DeclareLaunchArgument(
            'robot', default_value='imagined', choices=['imagined', 'sim'],
            description="the robot: 'imagined' (world_model_node) or 'sim' (sim_robot_node)"),
        DeclareLaunchArgument(
            'policy', default_value='',
            description="policy spec of the policy client ('' = no client), e.g. "
                        "'scripted:picker_expert' or 'openpi:HOST:PORT'"),
        DeclareLaunchArgument(
            'instruction', default_value='',
            description="the client's language instruction ('' = the robot's: the "
                        "simulator publishes its task's; with robot:=imagined the client "
                        'also publishes it, and the world model conditions the episode on '
                        'it)'),
        DeclareLaunchArgument(
            'model', default_value='default',
            description="world model of robot:=imagined (the node's model parameter)"),
        DeclareLaunchArgument(
            'task', default_value='pick_place',
            description="task of robot:=sim (the node's task parameter)"),
        DeclareLaunchArgument(
            'record_folder', default_value='$ROS_HOME/ctrl_world_ros/episodes',
            description="the robot's record_folder ('' = no recording)"),
        DeclareLaunchArgument(
            'max_steps', default_value='0',
            description="the client's max_steps: control steps of its episode (0 = "
                        'unlimited)'),
        DeclareLaunchArgument(
            'world_model_params_file', default_value=_config('world_model_node.yaml'),
            description='parameters file of world_model_node'),
        DeclareLaunchArgument(
            'sim_params_file', default_value=_config('sim_robot_node.yaml'),
            description='parameters file of sim_robot_node'),
        DeclareLaunchArgument(
            'client_params_file', default_value=_config('policy_client_node.yaml'),
            description='parameters file of policy_client_node'),
        world_model, sim, imagined_client, sim_client,
        _shutdown_on_exit(world_model, only_on_failure=False),
        _shutdown_on_exit(sim, only_on_failure=False),
        _shutdown_on_exit(imagined_client, only_on_failure=True),
        _shutdown_on_exit(sim_client, only_on_failure=True),
    ])
