# Sanitizer build of the C++ grid ingestion (GridView::validate + the header-only Sampler), out
# of tree and separate from the extension build:
#   cmake -S tests/cpp -B build/asan && cmake --build build/asan
# tests/test_asan.py does exactly this in a temporary folder.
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
