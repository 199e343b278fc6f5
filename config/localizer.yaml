# Parameters of the liteloc_ros `localizer` node, with their defaults
# (the table PARAMETERS in liteloc_ros/ros/params.py is the source of truth; test_node checks this
# file against it). Use: localizer --ros-args --params-file config/localizer.yaml -p map:=M
# When: [start] read once at start-up; [configure] read by the configure transition, writable
# only while the node is unconfigured; [runtime] may change at any time.
/**:
  ros__parameters:
    # [configure] Path of the .liteloc map file (required; ~/load_map switches maps later).
    map: ''
    # [start] Configure and activate at start-up. false: stay unconfigured for a lifecycle
    # manager (Nav2's: bond_timeout 0.0, rclpy nodes make no bond).
    autostart: true
    # Topic names are relative: they follow the node's namespace (__ns:=/robot1) and remap as
    # for any node (-r liteloc/pose:=/visual_pose). /tf, /tf_static, /diagnostics stay absolute.
    # [configure] Input images: raw sensor_msgs/Image on image_topic, or compressed
    # sensor_msgs/CompressedImage (JPEG / PNG) on <image_topic>/compressed.
    image_topic: camera/image_raw
    image_transport: raw
    # [configure] Input sensor_msgs/CameraInfo of the images.
    camera_info_topic: camera/camera_info
    # [configure] Optional prior pose in the map frame (PoseWithCovarianceStamped): of the camera
    # (prior_frame: camera) or of base_frame (prior_frame: base). initialpose (relative, as
    # AMCL's) always carries the base, needs base_frame and map_frame, and restarts tracking.
    prior_topic: liteloc/prior_pose
    prior_frame: camera
    # [configure] Outputs: the pose in map_frame (the camera, or base_frame when set), and one
    # LocalizationStatus per frame.
    pose_topic: liteloc/pose
    status_topic: liteloc/status
    # [configure] frame_id of published poses; priors must use it (or leave frame_id empty).
    map_frame: map
    # [configure] Robot base frame (REP 105, e.g. base_link); empty: publish the camera pose.
    base_frame: ''
    # [configure] Where base_frame -> the images' frame_id comes from: tf (/tf_static and /tf at
    # the image stamp, several hops composed; frames wait with WAITING_FOR_TRANSFORM until it
    # arrives), parameter (base_from_camera), auto (parameter unless base_from_camera is the
    # identity, else tf).
    camera_mount: auto
    # [configure] base_frame <- camera optical frame (REP 103 axes): [x, y, z, qx, qy, qz, qw],
    # used with camera_mount: parameter (or auto when it is not the identity);
    # translation = the optical centre in base coordinates. A non-unit quaternion or a NaN is a
    # configure error. Floats only: write 0.0, not 0.
    base_from_camera: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # [configure] Publish map_frame -> odom_frame on /tf (needs base_frame). Keep false when a
    # map-frame EKF (robot_localization) publishes map -> odom.
    publish_tf: false
    odom_frame: odom
    # [configure] nav_msgs/Odometry (odom_frame -> base_frame), used when /tf carries no
    # odom_frame -> base_frame chain (intermediate frames such as base_footprint are composed).
    odom_topic: odom
    # [configure] Odometry must be within this many seconds of the image stamp.
    odom_tolerance_s: 0.1
    # [configure] Republish rate of the latest map -> odom (Hz), and its future-dating (s).
    tf_rate: 20.0
    transform_tolerance: 1.0
    # [configure] Warn when CameraInfo's field of view / aspect ratio differs from the map's
    # training cameras by more than this fraction.
    camera_mismatch_tolerance: 0.1
    # [runtime] Frame-to-frame tracking: the last pose, moved by odometry (base_frame set and
    # odom -> base on /tf or odom_topic) or else by the motion model, seeds the next frame's
    # dense stage; the sparse stage runs only when tracking is lost or on ~/relocalize
    # (false: single-shot).
    tracking: true
    # [runtime] Without odometry, tracking relocalizes when the last good pose is older than
    # this (s); odometry bridges any gap.
    tracking_max_gap_s: 1.0
    # [runtime] Dense refinement iterations (0: sparse stage only).
    dense_iterations: 4
    # [runtime] K-means clusters for condensing dense matches (0 disables condensing).
    condense_k: 1024
    # [runtime] auto (prior used when the sparse stage fails) | always | never.
    prior_mode: auto
    # [runtime] When no sparse start is confirmed, start the dense stage from the mapping
    # views that look most like the image (maps made before they stored global descriptors
    # cannot; the log says so at configure). Off by default: on far views that see no mapped
    # surface they let wrong poses through.
    retrieval: false
    # [runtime] When no sparse start is confirmed, match the image to the few mapping views
    # that look most like it, one view at a time (LighterGlue), and start from the pose of
    # those matches (maps made before they stored view points cannot; the log says so at
    # configure): it localizes views far in angle from every mapping view.
    per_view_matching: true
    # [runtime] When an image fails, try it again turned about the optical axis, every 45
    # degrees (the two turns with the most per-view matches, or sparse inliers: a camera
    # mounted or held on its side); with a prior, a tracked pose or imu_topic the image is
    # turned upright by its roll in any case (and with imu_topic not searched).
    roll_search: true
    # [configure] sensor_msgs/Imu (empty: none): without a prior or a track its gravity gives
    # the image's roll (orientation when reported, else the accelerometer at about 1 g); the
    # mount is TF (image frame -> Imu frame_id), or the camera mount for an IMU in base_frame.
    imu_topic: ''
    # [configure] An Imu sample must be this close to the image stamp (seconds).
    imu_tolerance_s: 0.05
    # [runtime] A prior is used only if its stamp is within this many seconds of the image's.
    prior_timeout_s: 1.0
    # [configure] Torch device: cpu | cuda.
    device: cpu
    # [configure] QoS of the image and CameraInfo subscriptions: sensor_data (best effort) |
    # reliable.
    image_qos: sensor_data
    # [configure] Threads of each compute pool: torch, numba, faiss (0: the cores of the
    # process's CPU affinity).
    num_threads: 0
    # [configure] ~/map_cloud (PointCloud2, transient local) holds at most this many Gaussian
    # centres, intensity = opacity (0: not published).
    map_cloud_points: 50000
    # [runtime] Most ~/debug_image per second (the query with its inlier matches drawn; made
    # only while someone subscribes; 0: never).
    debug_rate: 1.0
    # [start] Period of /diagnostics messages, seconds.
    diagnostics_period_s: 1.0
