cmake_minimum_required(VERSION 3.18)
project(fastv2c LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)
find_package(Threads REQUIRED)

# Eigen's headers come from the cmeel-eigen wheel: find its prefix on the interpreter's sys.path.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import sys, pathlib; print(';'.join(str(p / 'cmeel.prefix') for p in map(pathlib.Path, sys.path) if (p / 'cmeel.prefix').is_dir()))"
  OUTPUT_VARIABLE FASTV2C_CMEEL_PREFIXES OUTPUT_STRIP_TRAILING_WHITESPACE)
list(APPEND CMAKE_PREFIX_PATH ${FASTV2C_CMEEL_PREFIXES})
find_package(Eigen3 3.3 REQUIRED NO_MODULE)

file(GLOB FASTV2C_CORE_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/csrc/*.cpp")
list(FILTER FASTV2C_CORE_SOURCES EXCLUDE REGEX ".*/bindings\\.cpp$")

# The pure C++ core: no Python in it.
add_library(fastv2c_core STATIC ${FASTV2C_CORE_SOURCES})
target_include_directories(fastv2c_core PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}/csrc")
target_link_libraries(fastv2c_core PUBLIC Eigen3::Eigen Threads::Threads)
# Bit-exact agreement with the NumPy reference: no contraction into FMA, no fast-math.
target_compile_options(fastv2c_core PUBLIC -O3 -ffp-contract=off -fno-fast-math)

pybind11_add_module(_core MODULE csrc/bindings.cpp)
target_link_libraries(_core PRIVATE fastv2c_core)
install(TARGETS _core LIBRARY DESTINATION fastv2c/voxel)
