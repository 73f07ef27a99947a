/// @file vdb_io.cpp
/// @brief OpenVDB level-set I/O.
#include "sdfbake/vdb_io.h"

#include <openvdb/openvdb.h>

namespace sdfbake {

std::string openvdb_version() { return openvdb::getLibraryVersionString(); }

}  // namespace sdfbake
