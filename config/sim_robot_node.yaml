# Parameters of the simulator robot node (defaults). Generated from
# ctrl_world_ros/ros/sim_robot_config.py (SimRobotNodeConfig); the test
# test/ros/test_sim_robot_node.py keeps this file and the dataclass equal.
# Use: --ros-args --params-file config/sim_robot_node.yaml
sim_robot_node:
  ros__parameters:
    # arm model: 'fr3' or 'panda' (joint limits)
    robot_model: fr3
    # joint and link name prefix; 'auto' = '<robot_model>_' (e.g. 'fr3_'), '' = no prefix
    joint_prefix: auto
    # joint velocity units of the commands: 'droid' (normalised, [-1, 1], 0.2 rad per step
    # per unit) or 'rad_s'
    velocity_units: droid
    # control steps after which the episode stops accepting commands until ~/reset (0 = no
    # limit)
    max_episode_steps: 0
    # encoding of the published images: 'rgb8' or 'bgra8' (what the ZED wrapper publishes)
    image_encoding: rgb8
    # simulated time of the first episode's step 0, s (sim time never goes back)
    sim_epoch_s: 0.0
    # wall-clock period, s, at which /clock repeats the current sim time while no chunk is
    # published (for late-joining use_sim_time clients; 0 = off)
    idle_clock_period_s: 0.1
    # folder of the per-episode MCAP files, created if needed; $ROS_HOME is the ROS_HOME
    # environment variable ('~/.ros' when unset, as for ROS logs) and ~ the home folder
    # ('' = no recording)
    record_folder: $ROS_HOME/ctrl_world_ros/episodes
    # at start-up, recover in place the unclosed episode files (of a killed node) found in
    # record_folder and log what was kept and dropped; files that a running node is
    # recording are left alone
    recover_episodes: true
    # names of the topics left empty: 'droid' or 'zed' (ZED-wrapper camera names)
    topic_preset: droid
    # input std_msgs/Float64MultiArray [7]: one step of joint velocities
    joint_velocity_topic: ''
    # input std_msgs/Float64MultiArray [1]: gripper position, 0 open .. 1 closed
    gripper_topic: ''
    # input std_msgs/Float64MultiArray [8]: DROID action (7 velocities + gripper)
    action_topic: ''
    # input trajectory_msgs/JointTrajectory: a whole chunk of <= chunk_steps steps
    action_chunk_topic: ''
    # output sensor_msgs/Image of view exterior_1
    exterior_1_image_topic: ''
    # output sensor_msgs/Image of view exterior_2
    exterior_2_image_topic: ''
    # output sensor_msgs/Image of the wrist view
    wrist_image_topic: ''
    # output sensor_msgs/CameraInfo of exterior_1 ('' = camera_info beside the image)
    exterior_1_camera_info_topic: ''
    # output sensor_msgs/CameraInfo of exterior_2 ('' = camera_info beside the image)
    exterior_2_camera_info_topic: ''
    # output sensor_msgs/CameraInfo of the wrist view ('' = camera_info beside the image)
    wrist_camera_info_topic: ''
    # output sensor_msgs/JointState: 7 arm joints + the finger joint
    joint_states_topic: ''
    # output geometry_msgs/PoseStamped: the flange pose in the base frame
    cartesian_pose_topic: ''
    # output rosgraph_msgs/Clock: the simulated time
    clock_topic: ''
    # task of the episodes ~/reset starts (dynamic: read at every reset): one of
    # 'pick_place', 'pick_place_size', 'pick_place_spatial', 'pick_place_unseen',
    # 'place_on_towel', 'push_to_region', 'stack'
    task: pick_place
    # random seed of the episodes ~/reset starts (dynamic: read at every reset): an
    # integer >= 0, or -1 = the previous episode's seed + 1 (0 for the first episode)
    seed: -1
    # MuJoCo physics steps per 1/15 s control step, 4 .. 256
    physics_substeps: 32
    # arm tracking calibration JSON ('' = the shipped one, fitted to the lag of the real
    # DROID arm)
    calibration: ''
    # test / debug aid: wall-clock wait, s, before every simulated control step, making a
    # chunk slow on purpose (SIGINT / SIGTERM still stop it at once; 0 = none)
    sim_step_delay_s: 0.0
    # uniform noise on the reset joint positions, +- rad (0 .. 0.3), drawn from the
    # episode seed
    reset_joint_noise: 0.0
    # control steps per simulated chunk (15 = 1 s at 15 Hz): commands are buffered and a
    # chunk is simulated, then published, as the world-model node does (1 = every command
    # step is simulated when it arrives)
    chunk_steps: 15
    # a partial chunk is simulated after this long (wall clock, s) without commands
    chunk_timeout_s: 0.5
    # bound on the command steps waiting to be simulated; further commands are refused
    # with a warning
    max_queued_steps: 150
    # rendered (published) image height, px, 8 .. 4096
    output_height: 192
    # rendered (published) image width, px, 8 .. 4096
    output_width: 320
    # publish a chunk's steps 1/15 s apart in wall-clock time (false = as a burst as soon
    # as the chunk is simulated)
    realtime_pacing: false
    # output std_msgs/String (transient local): the episode's instruction, published at
    # every reset
    instruction_topic: ''
    # output std_msgs/Bool (transient local): whether the task is fulfilled, every step
    success_topic: ~/success
    # output std_msgs/String (transient local): JSON of the ground-truth checks, every
    # step
    evaluation_topic: ~/evaluation
