# The compiled tick (teleop.ik.kernel._kernel), built by scikit-build-core on `pip install`.
# Pinocchio is used header-only from the pin wheel's cmeel prefix (no PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION:
# with -march=native that combination crashes on construction); Eigen and the urdfdom headers come from the
# build requirements cmeel-eigen and cmeel-urdfdom-headers. TELEOP_KERNEL=OFF skips the module: the package
# then runs on its numpy path (teleop.ik.kernel says so once).
cmake_minimum_required(VERSION 3.18...3.31)
project(teleop_kernel LANGUAGES CXX)

option(TELEOP_KERNEL "build the compiled IK kernel" ON)
if(NOT TELEOP_KERNEL)
  message(STATUS "teleop: TELEOP_KERNEL=OFF, the C++ kernel is not built (numpy path only)")
  return()
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)
execute_process(COMMAND "${Python_EXECUTABLE}" -c "import numpy; print(numpy.get_include())"
                OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE NUMPY_INCLUDE RESULT_VARIABLE _np)
if(NOT _np EQUAL 0)
  message(FATAL_ERROR "teleop kernel: numpy (a build requirement) is not importable")
endif()

# Every cmeel prefix on the build's path (the build environment holds pin, cmeel-eigen, cmeel-urdfdom-headers).
execute_process(COMMAND "${Python_EXECUTABLE}" -c
  "import sys, os; print(';'.join(p + '/cmeel.prefix' for p in sys.path if os.path.isdir(p + '/cmeel.prefix')))"
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE CMEEL_PREFIXES)
find_path(PINOCCHIO_INCLUDE pinocchio/multibody/model.hpp PATHS ${CMEEL_PREFIXES} PATH_SUFFIXES include NO_DEFAULT_PATH)
find_path(EIGEN_INCLUDE Eigen/Core PATHS ${CMEEL_PREFIXES} PATH_SUFFIXES include/eigen3 NO_DEFAULT_PATH)
find_path(URDFDOM_HEADERS_INCLUDE urdf_model/model.h PATHS ${CMEEL_PREFIXES} PATH_SUFFIXES include/urdfdom_headers NO_DEFAULT_PATH)
find_library(PINOCCHIO_PARSERS pinocchio_parsers PATHS ${CMEEL_PREFIXES} PATH_SUFFIXES lib NO_DEFAULT_PATH)
foreach(v PINOCCHIO_INCLUDE EIGEN_INCLUDE URDFDOM_HEADERS_INCLUDE PINOCCHIO_PARSERS)
  if(NOT ${v})
    message(FATAL_ERROR "teleop kernel: ${v} not found in the cmeel prefixes (${CMEEL_PREFIXES}); "
                        "install with TELEOP_KERNEL=OFF (SKBUILD_CMAKE_DEFINE=TELEOP_KERNEL=OFF) for the numpy path")
  endif()
endforeach()
get_filename_component(CMEEL_LIB "${PINOCCHIO_PARSERS}" DIRECTORY)
message(STATUS "teleop kernel: pinocchio ${PINOCCHIO_INCLUDE}, eigen ${EIGEN_INCLUDE}, libs ${CMEEL_LIB}")

# The sources (laid out as Pinocchio is): the algorithms in headers (common.hpp, stepper.hpp, robot.hpp,
# controller.hpp, solver.hpp, sim_arm.hpp, pipeline.hpp, loop.hpp, shaping.hpp), the bindings one file per area, module.cpp
# calling them. The files on Pinocchio's headers compile as ONE translation unit (a unity build, TELEOP_KERNEL_UNITY):
# each separately would parse and instantiate Pinocchio again, a slower full build on 2 cores. module.cpp comes
# first (it defines numpy's C API table, common.hpp). shaping_bind.cpp and frames.cpp have no Pinocchio headers
# and stay their own units, built beside it.
set(TELEOP_KERNEL_SOURCES module.cpp bind_step.cpp bind_robot.cpp bind_controller.cpp bind_pipeline.cpp
    bind_solver.cpp bind_loop.cpp)
option(TELEOP_KERNEL_UNITY "compile the kernel's Pinocchio files as one translation unit" ON)
# NOMINSIZE: nanobind_add_module would compile with -Os otherwise (2-3 x slower).
nanobind_add_module(_kernel NOMINSIZE ${TELEOP_KERNEL_SOURCES} shaping_bind.cpp frames.cpp)
if(TELEOP_KERNEL_UNITY)
  set_source_files_properties(${TELEOP_KERNEL_SOURCES} PROPERTIES UNITY_GROUP teleop_kernel)
  set_target_properties(_kernel PROPERTIES UNITY_BUILD ON UNITY_BUILD_MODE GROUP)
endif()
target_include_directories(_kernel SYSTEM PRIVATE ${NUMPY_INCLUDE} ${PINOCCHIO_INCLUDE} ${EIGEN_INCLUDE} ${URDFDOM_HEADERS_INCLUDE}
                           ${PINOCCHIO_INCLUDE}/urdfdom)
target_compile_definitions(_kernel PRIVATE BOOST_MPL_LIMIT_LIST_SIZE=30 BOOST_MPL_LIMIT_VECTOR_SIZE=30
                           PINOCCHIO_WITH_URDFDOM)
find_package(Threads REQUIRED)  # the native loop thread (loop.hpp)
target_link_libraries(_kernel PRIVATE ${PINOCCHIO_PARSERS} Threads::Threads ${CMAKE_DL_LIBS})  # dlopen: libmujoco
# The runtime libraries live in the installed pin wheel's cmeel prefix, next to teleop in site-packages:
# an rpath relative to the module, so it imports without `import pinocchio` first.
file(RELATIVE_PATH _up "/x/teleop/ik/kernel" "/x")
set_target_properties(_kernel PROPERTIES INSTALL_RPATH "$ORIGIN/${_up}/cmeel.prefix/lib;${CMEEL_LIB}"
                      BUILD_WITH_INSTALL_RPATH ON)
install(TARGETS _kernel LIBRARY DESTINATION teleop/ik/kernel)
