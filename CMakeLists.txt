cmake_minimum_required(VERSION 3.15...4.0)
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

option(CLC_NO_SIMD "the portable scalar core only, without SSE lanes (tests/test_portable_core.py)" OFF)

# The core, built for the baseline (SSE2 lanes on x86-64; the scalar code elsewhere) and, on
# x86-64, once more for x86-64-v3 (AVX2 CPUs: the same code in VEX encoding, whose
# three-operand forms drop the SSE code's register copies: 15% fewer instructions). The
# package imports the one the CPU runs (_core.py, by _cpu); both give the same floats.
function(clc_core name)
  python_add_library(${name} MODULE csrc/module.cpp csrc/brute_force.cpp csrc/cut.cpp csrc/block.cpp WITH_SOABI)
  target_link_libraries(${name} PRIVATE pybind11::headers)
  target_compile_definitions(${name} PRIVATE CLC_MODULE=${name})
  # Hidden symbols: the module exports only its init function, and calls inside it go direct
  # (not through the PLT), as pybind11's own pybind11_add_module does.
  set_target_properties(${name} PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
  # -fno-math-errno lets sqrt inline; no -ffast-math, and no contraction into fused
  # multiply-adds (which x86-64-v3's FMA would allow): results stay IEEE and the same on
  # every x86-64, in either build.
  target_compile_options(${name} PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-Wall -Wextra -O3 -fno-math-errno -ffp-contract=off>)
  if(CLC_NO_SIMD)
    target_compile_definitions(${name} PRIVATE CLC_NO_SIMD)
  endif()
  install(TARGETS ${name} DESTINATION coherent_lightcuts)
endfunction()

clc_core(_core_baseline)
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$" AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang"
   AND NOT CLC_NO_SIMD)
  clc_core(_core_v3)
  target_compile_options(_core_v3 PRIVATE -march=x86-64-v3)
endif()

# Which of the two this CPU runs, asked before either is loaded (built for the baseline).
python_add_library(_cpu MODULE csrc/cpu.cpp WITH_SOABI)
target_link_libraries(_cpu PRIVATE pybind11::headers)
set_target_properties(_cpu PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
install(TARGETS _cpu DESTINATION coherent_lightcuts)

# The built-in scenes ship inside the package so that they are usable by name after install.
install(DIRECTORY scenes/ DESTINATION coherent_lightcuts/scenes FILES_MATCHING PATTERN "*.toml")
