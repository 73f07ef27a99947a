/// @file obj_read.cpp
/// @brief read_plain_obj (obj_read.h): one pass over the bytes, numbers by std::from_chars.
#include "sdfbake/obj_read.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <system_error>

namespace sdfbake {

namespace {

inline bool is_blank(char c) { return c == ' ' || c == '\t' || c == '\r'; }  // CR: only before LF (breaks_elsewhere)
inline bool is_digit(char c) { return c >= '0' && c <= '9'; }
inline bool is_letter(char c) { return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z'); }

/// Whether the byte at q ends a line for Python's str.splitlines but not here (a lone CR, VT,
/// FF, the separators 0x1c–0x1e, NEL U+0085, U+2028, U+2029): the checked parser would then see
/// two lines where this one sees one (a comment's tail could be a vertex there), so such files
/// are left to it.
inline bool breaks_elsewhere(const char* data, const char* q, const char* end) {
    const unsigned char c = static_cast<unsigned char>(*q);
    switch (c) {
    case '\r': return q + 1 == end || q[1] != '\n';
    case 0x0b: case 0x0c: case 0x1c: case 0x1d: case 0x1e: return true;
    case 0x85: return q > data && static_cast<unsigned char>(q[-1]) == 0xc2;
    case 0xa8: case 0xa9:
        return q - data >= 2 && static_cast<unsigned char>(q[-2]) == 0xe2 && static_cast<unsigned char>(q[-1]) == 0x80;
    default: return false;
    }
}

/// A decimal number token [p, e) in the form [+-] digits [. digits] [e [+-] digits] (at least
/// one digit before the exponent), finite: its correctly rounded double.
bool number(const char* p, const char* e, double& out) {
    const char* q = p;
    if (q < e && (*q == '+' || *q == '-')) ++q;
    int digits = 0;
    while (q < e && is_digit(*q)) ++q, ++digits;
    if (q < e && *q == '.') {
        ++q;
        while (q < e && is_digit(*q)) ++q, ++digits;
    }
    if (digits == 0) return false;
    if (q < e && (*q == 'e' || *q == 'E')) {
        ++q;
        if (q < e && (*q == '+' || *q == '-')) ++q;
        const char* exp = q;
        while (q < e && is_digit(*q)) ++q;
        if (q == exp) return false;
    }
    if (q != e) return false;
    // from_chars takes no leading '+'; the form is checked above, so it reads the whole token
    const char* start = *p == '+' ? p + 1 : p;
    const auto r = std::from_chars(start, e, out, std::chars_format::general);
    return r.ec == std::errc() && r.ptr == e && std::isfinite(out);
}

/// A face token [p, e): a positive decimal index, optionally '/' and anything after it.
bool index(const char* p, const char* e, int64_t& out) {
    const char* q = p;
    int64_t v = 0;
    while (q < e && is_digit(*q)) {
        if (v > (int64_t(1) << 40)) return false;  // beyond any vertex count
        v = 10 * v + (*q - '0'), ++q;
    }
    if (q == p || (q < e && *q != '/') || v < 1) return false;
    out = v;
    return true;
}

}  // namespace

bool read_plain_obj(const char* data, size_t n, std::vector<double>& V, std::vector<int64_t>& F) {
    V.clear(), F.clear();
    V.reserve(n / 12), F.reserve(n / 8);
    const char* p = data;
    const char* end = data + n;
    int64_t max_index = 0;
    while (p < end) {
        const char* line_end = p;
        for (; line_end < end && *line_end != '\n'; ++line_end)
            if (breaks_elsewhere(data, line_end, end)) return false;
        if (line_end > p) {
            const char c0 = *p;
            if (!is_letter(c0) && c0 != '#') return false;
            const bool lone = (c0 == 'v' || c0 == 'f') && (p + 1 == line_end || is_blank(p[1]));
            if (lone) {
                if (p + 1 == line_end || p[1] != ' ') return false;
                const char* q = p + 2;
                int tokens = 0;
                while (true) {
                    while (q < line_end && is_blank(*q)) ++q;
                    if (q == line_end) break;
                    const char* t = q;
                    while (q < line_end && !is_blank(*q)) ++q;
                    if (++tokens > 3) return false;
                    if (c0 == 'v') {
                        double x;
                        if (!number(t, q, x)) return false;
                        V.push_back(x);
                    } else {
                        int64_t i;
                        if (!index(t, q, i)) return false;
                        max_index = std::max(max_index, i);
                        F.push_back(i - 1);
                    }
                }
                if (tokens != 3) return false;
            }
        }
        p = line_end + 1;
    }
    return !V.empty() && !F.empty() && max_index <= int64_t(V.size() / 3);
}

}  // namespace sdfbake
