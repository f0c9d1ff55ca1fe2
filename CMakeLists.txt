cmake_minimum_required(VERSION 3.15...4.0)
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

python_add_library(_core MODULE csrc/module.cpp csrc/brute_force.cpp csrc/cut.cpp csrc/block.cpp WITH_SOABI)
target_link_libraries(_core PRIVATE pybind11::headers)
# -fno-math-errno lets sqrt inline; no -ffast-math: results stay IEEE and deterministic.
target_compile_options(_core PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-Wall -Wextra -O3 -fno-math-errno>)
install(TARGETS _core DESTINATION coherent_lightcuts)

# The built-in scenes ship inside the package so that they are usable by name after install.
install(DIRECTORY scenes/ DESTINATION coherent_lightcuts/scenes FILES_MATCHING PATTERN "*.toml")
