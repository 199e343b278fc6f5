# A map-frame robot_localization EKF that fuses the liteloc_ros pose with the robot's odometry,
# and the liteloc_ros settings that go with it. Written from robot_localization's documentation
# for a ground robot; robot_localization is not installed here, so this file is checked only
# against the localizer's parameters, frames and topics (test/test_docs_reference.py).
#
# Use (one params file for both nodes):
#   ros2 run robot_localization ekf_node --ros-args -r __node:=ekf_filter_node_map \
#       -r odometry/filtered:=odometry/global --params-file config/robot_localization.yaml
#   localizer --ros-args --params-file config/robot_localization.yaml -p map:=/maps/site.liteloc
#
# This EKF publishes map -> odom, so the localizer must not (publish_tf: false): two publishers
# of one TF edge make the tree jump. The odom-frame EKF (wheels + IMU, world_frame: odom)
# publishes odom -> base_link and /odometry/filtered as usual.
ekf_filter_node_map:
  ros__parameters:
    frequency: 30.0
    two_d_mode: true                 # a ground robot; false in 3-D (then fuse z, roll, pitch)
    publish_tf: true
    world_frame: map                 # this EKF publishes map -> odom
    map_frame: map                   # = the localizer's map_frame
    odom_frame: odom                 # = the localizer's odom_frame
    base_link_frame: base_link       # = the localizer's base_frame
    # The visual poses arrive late (stamped with the image, after the localization's latency):
    # keep enough history to fuse them at their stamp.
    smooth_lagged_data: true
    history_length: 3.0              # s, above the pose latency p95 (up to 2.0 s on 2 CPU cores)
    # The odom-frame EKF's output, fused as velocities.
    odom0: /odometry/filtered
    odom0_config: [false, false, false,
                   false, false, false,
                   true,  true,  false,
                   false, false, true,
                   false, false, false]
    # The localizer's pose of base_link in map (PoseWithCovarianceStamped, its own covariance,
    # always positive definite): x, y and yaw in 2-D.
    pose0: /liteloc/pose
    pose0_config: [true,  true,  false,
                   false, false, true,
                   false, false, false,
                   false, false, false,
                   false, false, false]
    pose0_differential: false
    pose0_rejection_threshold: 5.0   # Mahalanobis gate against a wrong relocalization

localizer:
  ros__parameters:
    base_frame: base_link            # publish base_link's pose; the camera mount from /tf_static
    camera_mount: auto
    map_frame: map
    odom_frame: odom
    publish_tf: false                # the EKF above publishes map -> odom
