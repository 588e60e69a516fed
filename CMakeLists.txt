cmake_minimum_required(VERSION 3.18)
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

set(PYBIND11_FINDPYTHON ON)
find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

# cpp/tests/run_aarch64.sh builds the same sources, less bindings.cpp, for aarch64.
pybind11_add_module(_matcher
  cpp/bindings.cpp
  cpp/area.cpp
  cpp/cpu.cpp
  cpp/ncc.cpp
  cpp/kernels_scalar.cpp
  cpp/kernels_avx2.cpp
  cpp/kernels_avx512.cpp
  cpp/kernels_amx.cpp
  cpp/kernels_neon.cpp)
target_include_directories(_matcher PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/cpp)
# No -march / -m flags: on x86 the SIMD paths carry their own target attributes (cpp/platform.hpp)
# and are chosen at run time; elsewhere (e.g. aarch64) only the portable path is compiled.
if(MSVC)
  target_compile_options(_matcher PRIVATE /O2 /W4)
else()
  # errno and FP traps are not used, which lets the normalisation loops vectorise.
  # (-Wno-maybe-uninitialized: GCC 12 warns about its own _mm512_undefined_* in avx512fintrin.h;
  # -Wno-psabi: GCC notes the ABI of the vector types in ncc_f64_impl.hpp.)
  target_compile_options(_matcher PRIVATE -O3 -fno-math-errno -fno-trapping-math -Wall -Wextra
                         -Wno-maybe-uninitialized -Wno-psabi)
endif()
install(TARGETS _matcher DESTINATION fgam)

# The shipped model becomes fgam/models inside the wheel.
install(DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/models/ DESTINATION fgam/models
        PATTERN "README.md" EXCLUDE)
