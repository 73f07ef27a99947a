/// @file bindings.cpp
/// @brief The one binding file: checks dtype/shape, releases the GIL, calls the C++ core.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>

#include "sdfbake/grid.h"
#include "sdfbake/vdb_io.h"

namespace nb = nanobind;
using namespace nb::literals;

NB_MODULE(_core, m) {
    m.doc() = "sdfbake C++ core: grid sampling, OpenVDB I/O, frustum sphere tracer";

    // ---- OpenVDB ----------------------------------------------------------------------
    m.def("openvdb_version", &sdfbake::openvdb_version, "OpenVDB library version string.");
}
