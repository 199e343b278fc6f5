# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

# Stand-in for Jazzy's tf2_msgs (not on PyPI), reduced to TFMessage, whose definition is copied
# verbatim: the type hash covers field names and types, so it must equal upstream's
# (test/test_messages.py checks it). scripts/install.sh builds this only where
# `import tf2_msgs` fails.
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
