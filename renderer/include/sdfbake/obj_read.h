/// @file obj_read.h
/// @brief The plain OBJ in one pass: `v x y z` lines and triangles of positive indices
///        (`f a b c`, `f a/t/n …`), every other statement ignored — the common file, read at
///        memory speed. Anything else is refused (false), and the caller's line-by-line
///        parser reads it and names the problem (pipeline/meshio.py).
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace sdfbake {

/// Parse `data` (n bytes) as a plain OBJ into V (3 doubles a vertex, correctly rounded as
/// Python's float()) and F (3 zero-based indices a triangle). True only when every line is
/// empty or starts with a letter or '#'; every line whose first token is `v` or `f` is that
/// letter, one space, and exactly three tokens (separated and ended by spaces, tabs, a CR
/// before the LF); no byte breaks a line where Python's str.splitlines would and this does not
/// (a lone CR, VT, FF, 0x1c–0x1e, U+0085, U+2028, U+2029); a `v` token is a decimal number ([+-] digits [. digits] [e [+-] digits], finite); an
/// `f` token is a positive decimal index, optionally followed by '/' and anything but
/// whitespace; every index is at most the number of vertices; and there is at least one of
/// each. Otherwise false (V and F then hold partial data).
bool read_plain_obj(const char* data, size_t n, std::vector<double>& V, std::vector<int64_t>& F);

}  // namespace sdfbake
