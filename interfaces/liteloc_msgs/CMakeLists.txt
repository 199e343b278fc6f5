# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

# Interface package of liteloc_ros. The .msg and .srv files live in the repository's top-level
# msg/ and srv/ folders (two levels up); rosidl_generate_interfaces takes them as
# "<absolute base>:<relative>" tuples, so the generated types are named liteloc_msgs/msg/<Name>
# and liteloc_msgs/srv/<Name>.
cmake_minimum_required(VERSION 3.16)
project(liteloc_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

get_filename_component(LITELOC_REPO_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
file(GLOB _msg_files RELATIVE "${LITELOC_REPO_ROOT}" CONFIGURE_DEPENDS
  "${LITELOC_REPO_ROOT}/msg/*.msg")
file(GLOB _srv_files RELATIVE "${LITELOC_REPO_ROOT}" CONFIGURE_DEPENDS
  "${LITELOC_REPO_ROOT}/srv/*.srv")
list(SORT _msg_files)
list(SORT _srv_files)
if(NOT _msg_files)
  message(FATAL_ERROR "no .msg files found in ${LITELOC_REPO_ROOT}/msg")
endif()
set(_interfaces "")
foreach(_msg ${_msg_files} ${_srv_files})
  list(APPEND _interfaces "${LITELOC_REPO_ROOT}:${_msg}")
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  ${_interfaces}
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
