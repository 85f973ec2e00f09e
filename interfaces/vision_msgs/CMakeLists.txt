# vision_msgs: the ROS 2 ecosystem's standard detection messages, for hosts where no vision_msgs
# package exists (PyPI carries no wheel of it). The same interface definitions as upstream's
# vision_msgs 4.1 (ros-perception/vision_msgs, Apache-2.0) — same packages, names, fields and
# order, hence the same type hashes — so nodes built against upstream talk to these. On a ROS
# install with vision_msgs, use that one instead. tools/build_ros_msgs.sh builds this against
# the PyPI wheels (OPENRAL_PYPI_ROS=ON: ../cmake/openral_pypi_ros.cmake).
cmake_minimum_required(VERSION 3.16)
project(vision_msgs)

option(OPENRAL_PYPI_ROS
  "Building against ROS 2 wheels from PyPI: drop include directories their exported targets \
name but do not ship" OFF)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/BoundingBox2D.msg"
  "msg/BoundingBox2DArray.msg"
  "msg/BoundingBox3D.msg"
  "msg/BoundingBox3DArray.msg"
  "msg/Classification.msg"
  "msg/Detection2DArray.msg"
  "msg/Detection2D.msg"
  "msg/Detection3DArray.msg"
  "msg/Detection3D.msg"
  "msg/LabelInfo.msg"
  "msg/ObjectHypothesis.msg"
  "msg/ObjectHypothesisWithPose.msg"
  "msg/VisionClass.msg"
  "msg/Point2D.msg"
  "msg/Pose2D.msg"
  "msg/VisionInfo.msg"
  DEPENDENCIES std_msgs geometry_msgs
)

if(OPENRAL_PYPI_ROS)
  include(${CMAKE_CURRENT_SOURCE_DIR}/../cmake/openral_pypi_ros.cmake)
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
