# Parameters of the liteloc_ros `localizer` node, with their defaults
# (the table PARAMETERS in liteloc_ros/ros/node.py is the source of truth; test_node checks this
# file against it). Use: localizer --ros-args --params-file config/localizer.yaml -p map:=M
/**:
  ros__parameters:
    # Path of the .liteloc map file (required; read-only).
    map: ''
    # Input sensor_msgs/Image and sensor_msgs/CameraInfo topics.
    image_topic: /camera/image_raw
    camera_info_topic: /camera/camera_info
    # Optional prior camera pose in the map frame (geometry_msgs/PoseWithCovarianceStamped).
    prior_topic: /liteloc/prior_pose
    # Outputs: the camera pose in the map frame, and one LocalizationStatus per frame.
    pose_topic: /liteloc/pose
    status_topic: /liteloc/status
    # frame_id of published poses; priors must use it (or leave frame_id empty).
    map_frame: map
    # Dense refinement iterations (0: sparse stage only).
    dense_iterations: 4
    # K-means clusters for condensing dense matches (0 disables condensing).
    condense_k: 1024
    # auto (prior used when the sparse stage fails) | always | never.
    prior_mode: auto
    # A prior is used only if its stamp is within this many seconds of the image's (dynamic).
    prior_timeout_s: 1.0
    # Torch device: cpu | cuda.
    device: cpu
    # QoS of the image and CameraInfo subscriptions: sensor_data (best effort) | reliable.
    image_qos: sensor_data
    # Torch CPU threads (0: torch's default).
    num_threads: 0
    # Period of /diagnostics messages, seconds.
    diagnostics_period_s: 1.0
