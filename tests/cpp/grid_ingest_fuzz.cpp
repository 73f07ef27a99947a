/// @file grid_ingest_fuzz.cpp
/// @brief Sanitizer driver for the C++ grid ingestion: GridView::validate() + the Sampler.
///
/// Usage: grid_ingest_fuzz [--nan-points] DIR [DIR ...]. Each DIR holds `meta.txt` (lines `key value...`:
/// resolution, tiles, n_nodes, n_bricks, bits, voxel_size, origin x y z, seed) and one raw
/// little-endian blob per tensor (`tile_child.bin`, `tile_value.bin`, `node_child.bin`,
/// `node_value.bin`, `brick_data.bin`, `brick_offset.bin`, `brick_scale.bin`), written by
/// tests/test_asan.py. Every blob goes to its own exactly-sized heap buffer, so any read past
/// an array is an AddressSanitizer report. Like the binding, a blob whose size disagrees with
/// the counts is refused before validate(); a view validate() accepts is then sampled at
/// random points (inside, outside, on the boundary, ±inf, huge; NaN too with --nan-points)
/// with both interpolants, and every cell is located. Prints `DIR: valid <checksum>` or `DIR: refused: <why>`; exits 0
/// unless a file cannot be read (2). Sanitizer findings abort with their own report.
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <limits>
#include <map>
#include <memory>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "sdfbake/grid.h"
#include "sdfbake/sampler.h"

namespace {

struct Blob {
    std::unique_ptr<unsigned char[]> data;  // exactly `size` bytes (nullptr when empty)
    size_t size = 0;
};

bool read_blob(const std::string& path, Blob& out) {
    std::ifstream f(path, std::ios::binary | std::ios::ate);
    if (!f) return false;
    out.size = size_t(f.tellg());
    f.seekg(0);
    if (out.size) {
        out.data.reset(new unsigned char[out.size]);
        f.read(reinterpret_cast<char*>(out.data.get()), std::streamsize(out.size));
    }
    return bool(f) || out.size == 0;
}

std::map<std::string, std::vector<std::string>> read_meta(const std::string& path, bool& ok) {
    std::map<std::string, std::vector<std::string>> meta;
    std::ifstream f(path);
    ok = bool(f);
    std::string line;
    while (std::getline(f, line)) {
        std::istringstream s(line);
        std::string key, word;
        s >> key;
        while (s >> word) meta[key].push_back(word);
    }
    return meta;
}

long long as_int(const std::vector<std::string>& v, size_t i = 0) {
    return v.size() > i ? std::stoll(v[i]) : 0;
}
double as_double(const std::vector<std::string>& v, size_t i = 0) {
    return v.size() > i ? std::strtod(v[i].c_str(), nullptr) : 0.0;  // accepts nan / inf
}

int run_one(const std::string& dir, bool nan_points) {
    bool ok = false;
    auto meta = read_meta(dir + "/meta.txt", ok);
    if (!ok) {
        std::fprintf(stderr, "%s: cannot read meta.txt\n", dir.c_str());
        return 2;
    }
    const long long resolution = as_int(meta["resolution"]), tiles = as_int(meta["tiles"]);
    const long long n_nodes = as_int(meta["n_nodes"]), n_bricks = as_int(meta["n_bricks"]);
    const long long bits = as_int(meta["bits"]);
    auto refuse = [&](const std::string& why) {
        std::printf("%s: refused: %s\n", dir.c_str(), why.c_str());
        return 0;
    };
    // the binding's own checks: ints that fit, counts that match the arrays
    const long long kInt = std::numeric_limits<int>::max();
    if (resolution < -kInt || resolution > kInt || tiles < 0 || tiles > kInt || n_nodes < 0 ||
        n_nodes > kInt || n_bricks < 0 || n_bricks > kInt)
        return refuse("counts do not fit an int");
    if (bits != 8 && bits != 16) return refuse("bits must be 8 or 16");
    const char* names[] = {"tile_child", "tile_value", "node_child", "node_value",
                           "brick_data", "brick_offset", "brick_scale"};
    std::map<std::string, Blob> blobs;
    for (const char* name : names)
        if (!read_blob(dir + "/" + name + ".bin", blobs[name])) {
            std::fprintf(stderr, "%s: cannot read %s.bin\n", dir.c_str(), name);
            return 2;
        }
    // sizes in elements, as the binding's require_array() compares shapes (in 128 bits: no wrap)
    const __int128 t3 = __int128(tiles) * tiles * tiles, slots = __int128(n_nodes) * 512;
    const __int128 samples = __int128(n_bricks) * 729;
    const __int128 want[] = {t3 * 4, t3 * 4, slots * 4, slots * 2, samples * (bits / 8),
                             __int128(n_bricks) * 4, __int128(n_bricks) * 4};
    for (int i = 0; i < 7; ++i)
        if (__int128(blobs[names[i]].size) != want[i])
            return refuse(std::string(names[i]) + ": size does not match the counts");
    const long long expected_tiles = (resolution / 8 + 7) / 8;
    if (resolution > 0 && resolution % 8 == 0 && tiles != expected_tiles)
        return refuse("tile_child shape does not match the resolution");

    sdfbake::GridView v;
    v.resolution = int(resolution);
    v.tiles = int(tiles);
    v.n_nodes = int(n_nodes);
    v.n_bricks = int(n_bricks);
    v.bits = int(bits);
    v.voxel_size = as_double(meta["voxel_size"]);
    for (int a = 0; a < 3; ++a) v.origin[a] = as_double(meta["origin"], size_t(a));
    auto ptr = [&](const char* name) -> const void* {
        // a zero-size array still has a valid pointer (as numpy gives)
        static const unsigned char kEmpty[8] = {};
        return blobs[name].size ? blobs[name].data.get() : kEmpty;
    };
    v.tile_child = static_cast<const int32_t*>(ptr("tile_child"));
    v.tile_value = static_cast<const float*>(ptr("tile_value"));
    v.node_child = static_cast<const int32_t*>(ptr("node_child"));
    v.node_value = static_cast<const uint16_t*>(ptr("node_value"));
    v.brick_data = ptr("brick_data");
    v.brick_offset = static_cast<const float*>(ptr("brick_offset"));
    v.brick_scale = static_cast<const float*>(ptr("brick_scale"));
    const std::string problem = v.validate();
    if (!problem.empty()) return refuse(problem);

    const sdfbake::Sampler s(v);
    const float n = float(v.resolution);
    std::mt19937_64 rng(uint64_t(as_int(meta["seed"])));
    std::uniform_real_distribution<float> wide(-0.5f * n, 1.5f * n), unit(0.0f, 1.0f);
    const float inf = std::numeric_limits<float>::infinity();
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float specials[] = {nan_points ? nan : 0.0f, nan_points ? -nan : 0.0f, 0.0f, n, n - 1e-4f, 1e-4f, -1e-4f, n + 1e-4f, 1e30f, -1e30f, inf, -inf,
                              std::nextafter(n, 0.0f), 8.0f, 64.0f, 63.9999f};
    double checksum = 0;
    auto probe = [&](const float p[3]) {
        for (auto interp : {sdfbake::Interpolation::Trilinear, sdfbake::Interpolation::Tetrahedral}) {
            const float d = s.value(p, interp);
            if (std::isfinite(d)) checksum += d;
        }
    };
    for (int i = 0; i < 4000; ++i) {
        float p[3];
        for (float& c : p) {
            const float r = unit(rng);
            c = r < 0.7f ? wide(rng) : r < 0.9f ? unit(rng) * n : specials[rng() % std::size(specials)];
        }
        probe(p);
    }
    // every cell of the domain through locate_cell (the tracer's DDA path)
    const int cells = v.resolution;
    const int step = cells > 64 ? cells / 64 : 1;
    for (int x = 0; x < cells; x += step)
        for (int y = 0; y < cells; y += step)
            for (int z = 0; z < cells; z += step) {
                const int cell[3] = {x, y, z};
                const sdfbake::Region r = s.locate_cell(cell);
                if (r.kind == sdfbake::RegionKind::Brick) {
                    float c[8];
                    s.corners(r.brick, x & 7, y & 7, z & 7, c);
                    for (float f : c)
                        if (std::isfinite(f)) checksum += f;
                } else if (std::isfinite(r.value)) {
                    checksum += r.value;
                }
            }
    checksum += s.max_quant_error();
    std::printf("%s: valid %.6g\n", dir.c_str(), checksum);
    return 0;
}

}  // namespace

int main(int argc, char** argv) {
    int first = 1;
    const bool nan_points = argc > 1 && std::string(argv[1]) == "--nan-points";
    first += nan_points;
    if (argc <= first) {
        std::fprintf(stderr, "usage: %s [--nan-points] DIR [DIR ...]\n", argv[0]);
        return 2;
    }
    int rc = 0;
    for (int i = first; i < argc; ++i) rc = std::max(rc, run_one(argv[i], nan_points));
    return rc;
}
