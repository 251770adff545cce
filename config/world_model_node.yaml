# Parameters of the world-model node (defaults). Generated from
# ctrl_world_ros/ros/node_config.py (WorldModelNodeConfig); the test
# test/ros/test_world_model_node.py keeps this file and the dataclass equal.
# Use: --ros-args --params-file config/world_model_node.yaml
world_model_node:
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
    # world model: 'default' (the trained model shipped in the package), another config
    # name or 'random:NAME' (RANDOM untrained weights, logged as an error on every reset),
    # or a checkpoint folder (config.json + model.safetensors)
    model: default
    # torch device of the model: 'cpu', 'cuda', 'cuda:1', ...
    device: cpu
    # torch CPU threads (0 = torch default)
    torch_threads: 0
    # diffusion sampler preset of latent models (the compositing default has its own few-
    # step sampler): 'fast' (8 Euler steps), 'official' (50 Euler steps, as Ctrl-World),
    # 'accurate' (25 Heun steps) or 'fidelity' (4 Euler steps, latent_default's best open-
    # loop PSNR)
    sampler_preset: fast
    # sampler steps (0 = the preset's; the compositing default: 1)
    steps: 0
    # classifier-free guidance weight of the last future frame, >= 1 (0 = the preset's; 1
    # = no guidance)
    guidance: 0.0
    # history frames: 'stride' (fixed indices into the frame memory, as the reference
    # code) or 'pose' (retrieval by pose, as the paper)
    history_mode: stride
    # images of the control steps between predicted 5 Hz frames: 'hold' or 'interpolate'
    frame_fill: hold
    # joint-velocity -> joint-position adapter: 'impedance_history' (the default: the
    # fitted physical model of the arm under DROID's impedance control given the last 10
    # commands the node ran and the joints it reported, fewer before 10 have run, none in
    # an episode's first chunk), 'impedance' (that model without the history), 'tracking'
    # (fitted lag model), 'naive' (DROID target integration), 'mlp', 'impedance:PATH',
    # 'impedance_history:PATH', 'tracking:PATH', 'mlp:PATH' or 'official:PATH' (the
    # official Ctrl-World adapter weights)
    adapter: impedance_history
    # random seed; episode k (1, 2, ...) uses seed + k - 1
    seed: 0
    # test / debug aid: wall-clock wait, s, before every sampler step, making a prediction
    # slow on purpose (SIGINT / SIGTERM still stop it at once; 0 = none)
    sampler_step_delay_s: 0.0
    # control steps per predicted chunk (15 = 1 s at 15 Hz)
    chunk_steps: 15
    # a partial chunk is predicted after this long (wall clock, s) without commands
    chunk_timeout_s: 0.5
    # bound on the command steps waiting for prediction; further commands are refused with
    # a warning
    max_queued_steps: 150
    # where episodes start: a DROID-format annotation JSON (frame initial_frame), an MCAP
    # episode (its first images and joint state), 'neutral' (a grey scene at
    # initial_joints, with a warning) or '' (initial_images if set, else the shipped
    # simulator start frame)
    initial_observation: ''
    # video frame of the DROID annotation to start from
    initial_frame: 0
    # three image files (exterior_1, exterior_2, wrist) to start from, with initial_joints
    # and initial_gripper
    initial_images: []
    # initial joint positions [7], rad, for initial_images or the neutral scene (empty =
    # the DROID reset pose)
    initial_joints: []
    # initial gripper position, 0 open .. 1 closed, for initial_images or the neutral
    # scene
    initial_gripper: 0.0
    # language instruction of the first episode (the latest message on instruction_topic
    # replaces it from the next reset on)
    instruction: ''
    # published image height, px (0 = the model's view height; set both or neither)
    output_height: 0
    # published image width, px (0 = the model's view width; set both or neither)
    output_width: 0
    # publish a chunk's steps 1/15 s apart in wall-clock time (false = as a burst as soon
    # as the chunk is predicted)
    realtime_pacing: false
    # input std_msgs/String (transient local): the language instruction
    instruction_topic: ''
