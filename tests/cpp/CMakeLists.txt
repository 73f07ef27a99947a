# Sanitizer builds of C++ tests, out of tree and separate from the extension build:
#   cmake -S tests/cpp -B build/asan && cmake --build build/asan
# builds grid_ingest_fuzz, the grid ingestion's driver (GridView::validate + the header-only
# Sampler; tests/test_asan.py does exactly this in a temporary folder), obj_read_fuzz, the plain
# OBJ reader's (test_asan.py too), and
#   cmake --build build/asan --target tracer_units
# the unit tests of the tracer's pure pieces (tests/test_tracer_units.py).
cmake_minimum_required(VERSION 3.18)
project(sdfbake_sanitizer_tests LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(SDFBAKE_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." CACHE PATH "the sdfbake source tree")
set(SDFBAKE_SANITIZERS "address,undefined" CACHE STRING "-fsanitize= list")

add_executable(grid_ingest_fuzz grid_ingest_fuzz.cpp "${SDFBAKE_ROOT}/renderer/src/grid.cpp")
target_include_directories(grid_ingest_fuzz PRIVATE "${SDFBAKE_ROOT}/renderer/include")
# -O1 keeps the reports readable and the run quick; no recovery: the first finding aborts
target_compile_options(grid_ingest_fuzz PRIVATE -g -O1 -fno-omit-frame-pointer
                       -fsanitize=${SDFBAKE_SANITIZERS} -fno-sanitize-recover=all)
target_link_options(grid_ingest_fuzz PRIVATE -fsanitize=${SDFBAKE_SANITIZERS})

add_executable(obj_read_fuzz obj_read_fuzz.cpp "${SDFBAKE_ROOT}/renderer/src/obj_read.cpp")
target_include_directories(obj_read_fuzz PRIVATE "${SDFBAKE_ROOT}/renderer/include")
target_compile_options(obj_read_fuzz PRIVATE -g -O1 -fno-omit-frame-pointer
                       -fsanitize=${SDFBAKE_SANITIZERS} -fno-sanitize-recover=all)
target_link_options(obj_read_fuzz PRIVATE -fsanitize=${SDFBAKE_SANITIZERS})

# The tracer's pure pieces: the cell solve (a private header), the distance transforms (TBB),
# the image pool, the sampler. Not in `all`: the grid ingestion's build does not need TBB.
find_package(TBB QUIET)
if(TBB_FOUND)
  add_executable(tracer_units EXCLUDE_FROM_ALL tracer_units.cpp "${SDFBAKE_ROOT}/renderer/src/image_pool.cpp"
                 "${SDFBAKE_ROOT}/renderer/src/grid.cpp")
  target_include_directories(tracer_units PRIVATE "${SDFBAKE_ROOT}/renderer/include" "${SDFBAKE_ROOT}/renderer/src")
  target_link_libraries(tracer_units PRIVATE TBB::tbb)
  target_compile_options(tracer_units PRIVATE -g -O1 -fno-omit-frame-pointer
                         -fsanitize=${SDFBAKE_SANITIZERS} -fno-sanitize-recover=all)
  target_link_options(tracer_units PRIVATE -fsanitize=${SDFBAKE_SANITIZERS})
endif()
