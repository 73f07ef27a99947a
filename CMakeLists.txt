cmake_minimum_required(VERSION 3.18)
project(sdfbake_renderer LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Python 3.10 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)

# Debian ships FindOpenVDB.cmake under lib/<arch>/cmake/OpenVDB.
file(GLOB _openvdb_module_dirs /usr/lib/*/cmake/OpenVDB /usr/local/lib/cmake/OpenVDB)
list(APPEND CMAKE_MODULE_PATH ${_openvdb_module_dirs})
find_package(OpenVDB REQUIRED)
find_package(TBB REQUIRED)
# Validation's reference ray caster (Debian's libembree-dev).
find_package(embree 3 CONFIG REQUIRED)

# The C++ core: no Python in it, testable on its own.
add_library(sdfbake_core STATIC
  renderer/src/grid.cpp
  renderer/src/vdb_io.cpp
  renderer/src/tracer.cpp
  renderer/src/brick_map.cpp
  renderer/src/trace_cache.cpp
  renderer/src/camera.cpp
  renderer/src/image_pool.cpp
  renderer/src/bake.cpp
  renderer/src/winding.cpp
  renderer/src/obj_read.cpp
  renderer/src/framing.cpp
  renderer/src/quantize.cpp
  renderer/src/reference.cpp
)
# The bake's AVX2 and portable kernels must round alike (bit-identical grids on either path), and
# quantization must round as its numpy reference does: no FMA contraction in either.
set_source_files_properties(renderer/src/bake.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off;-Wno-psabi")
set_source_files_properties(renderer/src/quantize.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")
target_include_directories(sdfbake_core PUBLIC renderer/include)
target_link_libraries(sdfbake_core PUBLIC OpenVDB::openvdb TBB::tbb embree)
target_compile_options(sdfbake_core PRIVATE -O3 -fno-math-errno -Wall -Wextra)

nanobind_add_module(_core NB_STATIC renderer/bindings.cpp)
target_link_libraries(_core PRIVATE sdfbake_core)
install(TARGETS _core LIBRARY DESTINATION sdfbake/renderer)
# The workflow travels with the package so `sdfbake bake` works from any folder.
install(FILES Snakefile DESTINATION sdfbake/pipeline)
