# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The thin ROS 2 layer: the ``localizer`` node, message conversions, bag tools and the demo.

The only part of the package that imports rclpy or ROS message packages (a test checks it).
"""
