# openral_msgs: the openral perception bus's ROS 2 interface package.
#
# A plain ament_cmake interface package: drop it into a colcon workspace and `colcon build` it.
# tools/build_ros_msgs.sh also builds it against ROS 2 wheels from PyPI (no ROS install); that
# build sets OPENRAL_PYPI_ROS=ON for the one workaround such wheels need
# (../cmake/openral_pypi_ros.cmake).
cmake_minimum_required(VERSION 3.16)
project(openral_msgs)

option(OPENRAL_PYPI_ROS
  "Building against ROS 2 wheels from PyPI: drop include directories their exported targets \
name but do not ship" OFF)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
# An action's generated goal/result/feedback services and its feedback message use these.
find_package(action_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(unique_identifier_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectDetection2D.msg"
  "msg/ObjectsMetadata.msg"
  "srv/ListSkills.srv"
  "action/ExecuteSkill.action"
  DEPENDENCIES std_msgs action_msgs builtin_interfaces unique_identifier_msgs
)

if(OPENRAL_PYPI_ROS)
  include(${CMAKE_CURRENT_SOURCE_DIR}/../cmake/openral_pypi_ros.cmake)
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
