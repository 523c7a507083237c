cmake_minimum_required(VERSION 3.8)
project(nr_reloc_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RelocalizationStatus.msg"
  "srv/Relocalize.srv"
  DEPENDENCIES std_msgs geometry_msgs
)

# ROS 2 from pip wheels: the wheels' exported CMake targets carry the include directories of the
# machine that built them (a manylinux Python and a NumPy path that do not exist here), which makes
# CMake stop with "Imported target ... includes non-existent path". Point those targets at this
# interpreter's include directories. On a normal ROS install every path exists and nothing changes.
find_package(Python3 COMPONENTS Interpreter Development.Module NumPy)
if(Python3_FOUND AND Python3_NumPy_FOUND)
  get_property(_nr_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_dir ${CMAKE_CURRENT_BINARY_DIR} ${CMAKE_CURRENT_SOURCE_DIR})
    get_property(_more DIRECTORY ${_dir} PROPERTY IMPORTED_TARGETS)
    list(APPEND _nr_targets ${_more})
  endforeach()
  list(REMOVE_DUPLICATES _nr_targets)
  foreach(_tgt ${_nr_targets})
    get_target_property(_incs ${_tgt} INTERFACE_INCLUDE_DIRECTORIES)
    if(_incs)
      set(_fixed "")
      set(_changed FALSE)
      foreach(_inc ${_incs})
        if(NOT _inc MATCHES "^\\$<" AND NOT EXISTS "${_inc}")
          set(_changed TRUE)
          if(_inc MATCHES "numpy")
            list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
          elseif(_inc MATCHES "python3")
            list(APPEND _fixed ${Python3_INCLUDE_DIRS})
          endif()
        else()
          list(APPEND _fixed "${_inc}")
        endif()
      endforeach()
      if(_changed)
        list(REMOVE_DUPLICATES _fixed)
        set_target_properties(${_tgt} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
      endif()
    endif()
  endforeach()
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
