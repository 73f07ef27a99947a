/// @file vdb_io.h
/// @brief OpenVDB level-set I/O and OpenVDB's own mesh → level set (the speed peer).
#pragma once

#include <string>

namespace sdfbake {

/// OpenVDB library version string, e.g. "10.0.1".
std::string openvdb_version();

}  // namespace sdfbake
