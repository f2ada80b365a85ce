# libubvms_plugins: the project's MuJoCo engine plugins (every *.cc in this directory), built by
# the package's own install (scikit-build-core, pyproject.toml) against the headers and
# libmujoco of the mujoco wheel in the build environment, installed as twin/physics/native/.
cmake_minimum_required(VERSION 3.18)
project(ubvms_plugins LANGUAGES NONE)

# A clear message, not CMake's generic one, when there is no C++ compiler.
include(CheckLanguage)
check_language(CXX)
if(NOT CMAKE_CXX_COMPILER)
  message(FATAL_ERROR
    "ubvms-twin: no C++ compiler found. The package builds a MuJoCo plugin library "
    "(twin/physics/native/*.cc) and needs a C++17 compiler: install one (Debian/Ubuntu: "
    "apt-get install g++; macOS: xcode-select --install) or point CXX at it, then reinstall "
    "(pip install -e .).")
endif()
enable_language(CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()

# The mujoco Python package of the build environment: its headers and its libmujoco.
find_package(Python COMPONENTS Interpreter REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))"
  OUTPUT_VARIABLE MUJOCO_PY_DIR
  ERROR_VARIABLE MUJOCO_PY_ERROR
  RESULT_VARIABLE MUJOCO_PY_RESULT
  OUTPUT_STRIP_TRAILING_WHITESPACE)
if(NOT MUJOCO_PY_RESULT EQUAL 0)
  message(FATAL_ERROR
    "ubvms-twin: cannot import mujoco with ${Python_EXECUTABLE} (it is a build requirement, "
    "pyproject.toml [build-system]): ${MUJOCO_PY_ERROR}")
endif()
set(MUJOCO_INCLUDE_DIR "${MUJOCO_PY_DIR}/include")
if(NOT EXISTS "${MUJOCO_INCLUDE_DIR}/mujoco/mujoco.h")
  message(FATAL_ERROR "ubvms-twin: the mujoco package at ${MUJOCO_PY_DIR} has no headers "
    "(include/mujoco/mujoco.h)")
endif()
file(GLOB MUJOCO_LIBRARY
  "${MUJOCO_PY_DIR}/libmujoco.so.*" "${MUJOCO_PY_DIR}/libmujoco.*.dylib"
  "${MUJOCO_PY_DIR}/mujoco.lib")
list(LENGTH MUJOCO_LIBRARY MUJOCO_LIBRARY_COUNT)
if(NOT MUJOCO_LIBRARY_COUNT EQUAL 1)
  message(FATAL_ERROR "ubvms-twin: expected one libmujoco in ${MUJOCO_PY_DIR}, found: "
    "'${MUJOCO_LIBRARY}'")
endif()
file(STRINGS "${MUJOCO_INCLUDE_DIR}/mujoco/mujoco.h" MUJOCO_VERSION_LINE
  REGEX "^#define mjVERSION_HEADER [0-9]+")
message(STATUS "ubvms-twin: MuJoCo ${MUJOCO_VERSION_LINE}; library ${MUJOCO_LIBRARY}")

file(GLOB UBVMS_PLUGIN_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/*.cc")
add_library(ubvms_plugins SHARED ${UBVMS_PLUGIN_SOURCES})
target_include_directories(ubvms_plugins PRIVATE "${MUJOCO_INCLUDE_DIR}")
target_link_libraries(ubvms_plugins PRIVATE "${MUJOCO_LIBRARY}")
# Plain IEEE arithmetic (no FMA contraction, no fast-math): the plugin must reproduce
# twin/physics/fluid.py's numbers. Only the plugins' registration and the version function are exported.
target_compile_options(ubvms_plugins PRIVATE -Wall -Wextra -Wno-unused-parameter
  -ffp-contract=off)
# twin/physics/native/ -> ../../../mujoco in site-packages. The loader only ever loads the library after
# `import mujoco`, so the dynamic linker finds libmujoco (by its versioned soname) already loaded.
if(APPLE)
  set(UBVMS_RPATH "@loader_path/../../../mujoco")
else()
  set(UBVMS_RPATH "$ORIGIN/../../../mujoco")
endif()
set_target_properties(ubvms_plugins PROPERTIES
  CXX_VISIBILITY_PRESET hidden
  VISIBILITY_INLINES_HIDDEN ON
  INSTALL_RPATH "${UBVMS_RPATH}")

install(TARGETS ubvms_plugins
  LIBRARY DESTINATION twin/physics/native
  RUNTIME DESTINATION twin/physics/native)
