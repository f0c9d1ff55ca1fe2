cmake_minimum_required(VERSION 3.15...4.0)
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

python_add_library(_core MODULE csrc/module.cpp csrc/brute_force.cpp csrc/cut.cpp csrc/block.cpp WITH_SOABI)
target_link_libraries(_core PRIVATE pybind11::headers)
# Hidden symbols: the module exports only its init function, and calls inside it go direct
# (not through the PLT), as pybind11's own pybind11_add_module does.
set_target_properties(_core PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
# -fno-math-errno lets sqrt inline; no -ffast-math, and no contraction into fused multiply-adds
# (which a -march with FMA would allow): results stay IEEE and the same on every x86-64.
target_compile_options(_core PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-Wall -Wextra -O3 -fno-math-errno -ffp-contract=off>)
option(CLC_NO_SIMD "the portable scalar core only, without SSE lanes (tests/test_portable_core.py)" OFF)
if(CLC_NO_SIMD)
  target_compile_definitions(_core PRIVATE CLC_NO_SIMD)
endif()
install(TARGETS _core DESTINATION coherent_lightcuts)

# The built-in scenes ship inside the package so that they are usable by name after install.
install(DIRECTORY scenes/ DESTINATION coherent_lightcuts/scenes FILES_MATCHING PATTERN "*.toml")
