# ZED ROS 2 wrapper naming for the three camera views, as a parameters overlay:
#   --ros-args --params-file config/world_model_node.yaml --params-file config/zed_topics.yaml
# One ZED per view with camera_name = the view name, left image (what DROID uses), in
# the ZED wrapper's encoding (bgra8). Camera-info topics follow as the image topics'
# camera_info siblings (/exterior_1/zed_node/left/camera_info, ...). The names equal the
# 'zed' entry of TOPIC_PRESETS in ctrl_world_ros/ros/node_config.py (a test checks it);
# topic_preset: zed alone gives the same names.
world_model_node:
  ros__parameters:
    topic_preset: zed
    image_encoding: bgra8
    exterior_1_image_topic: /exterior_1/zed_node/left/image_rect_color
    exterior_2_image_topic: /exterior_2/zed_node/left/image_rect_color
    wrist_image_topic: /wrist/zed_node/left/image_rect_color
