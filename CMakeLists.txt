# Builds the same kernels as setup.py, without Python, plus a C++ test (ctest), for sanitizers
# and IDEs:  cmake -S . -B build && cmake --build build && ctest --test-dir build
cmake_minimum_required(VERSION 3.16)
project(sspn_ops_kernels CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

add_library(sspn_kernels STATIC
  csrc/common/cpu_isa.cpp
  csrc/common/parallel_for.cpp
  csrc/common/workspace.cpp
  csrc/propagate/config.cpp
  csrc/propagate/forward.cpp
  csrc/propagate/padded_forward.cpp
  csrc/propagate/backward.cpp
  csrc/deformable/deformable.cpp)
target_include_directories(sspn_kernels PUBLIC csrc)
target_compile_options(sspn_kernels PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-Wall -Wextra -fno-math-errno -ffp-contract=off -Wno-psabi>)
set_target_properties(sspn_kernels PROPERTIES POSITION_INDEPENDENT_CODE ON)

option(SSPN_OPENMP "Run the kernels' row loops through OpenMP" ON)
if(SSPN_OPENMP)
  find_package(OpenMP)
  if(OpenMP_CXX_FOUND)
    target_link_libraries(sspn_kernels PUBLIC OpenMP::OpenMP_CXX)
  endif()
endif()
find_package(Threads REQUIRED)
target_link_libraries(sspn_kernels PUBLIC Threads::Threads)

enable_testing()
add_executable(test_propagate tests/cpp/test_propagate.cpp)
target_link_libraries(test_propagate PRIVATE sspn_kernels)
add_test(NAME propagate COMMAND test_propagate)
