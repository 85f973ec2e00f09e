# openral_msgs: the openral perception bus's ROS 2 interface package.
#
# A plain ament_cmake interface package: drop it into a colcon workspace and `colcon build` it.
# tools/build_ros_msgs.sh also builds it against ROS 2 wheels from PyPI (no ROS install); that
# build sets OPENRAL_PYPI_ROS=ON for the one workaround such wheels need (see below).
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
  # The wheels' exported CMake targets (e.g. std_msgs::std_msgs__rosidl_generator_py) list
  # include directories of the container they were built in, which do not exist here; CMake
  # refuses to generate with a non-existent imported include directory. Keep only the ones
  # that exist. A normal ROS install never takes this branch (and has no such entries).
  if(CMAKE_VERSION VERSION_LESS 3.21)
    message(FATAL_ERROR "OPENRAL_PYPI_ROS needs CMake >= 3.21 (IMPORTED_TARGETS)")
  endif()
  get_directory_property(_openral_imported IMPORTED_TARGETS)
  foreach(_target IN LISTS _openral_imported)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_kept "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^\\$<" OR EXISTS "${_dir}")
        list(APPEND _kept "${_dir}")
      endif()
    endforeach()
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endforeach()
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
