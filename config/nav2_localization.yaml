# The liteloc_ros localizer in Nav2's localization slot (where AMCL would run), started by
# Nav2's lifecycle manager; the localizer publishes map -> odom itself (no map-frame EKF).
# Written from Nav2's documentation; Nav2 is not installed here, so this file is checked only
# against the localizer's parameters (test/test_docs_reference.py).
#
# Use:
#   localizer --ros-args --params-file config/nav2_localization.yaml -p map:=/maps/site.liteloc
#   ros2 run nav2_lifecycle_manager lifecycle_manager --ros-args \
#       -r __node:=lifecycle_manager_localization --params-file config/nav2_localization.yaml
lifecycle_manager_localization:
  ros__parameters:
    autostart: true
    node_names: ['localizer']        # in place of (or beside) amcl
    bond_timeout: 0.0                # rclpy lifecycle nodes make no bond

localizer:
  ros__parameters:
    autostart: false                 # the lifecycle manager configures and activates it
    base_frame: base_link            # publish base_link's pose; the camera mount from /tf_static
    camera_mount: auto
    map_frame: map
    odom_frame: odom
    publish_tf: true                 # map -> odom, from odom -> base_link on /tf (or odom_topic)
    transform_tolerance: 1.0         # map -> odom stamped now + this, as AMCL does
