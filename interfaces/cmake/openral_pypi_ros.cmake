# Building an interface package against ROS 2 wheels from PyPI (tools/build_ros_msgs.sh sets
# OPENRAL_PYPI_ROS=ON and includes this after rosidl_generate_interfaces): the wheels' exported
# CMake targets (e.g. std_msgs::std_msgs__rosidl_generator_py) list include directories of the
# container they were built in, which do not exist here, and CMake refuses to generate with a
# non-existent imported include directory. Keep only the ones that exist. A normal ROS install
# never includes this (and has no such entries).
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
