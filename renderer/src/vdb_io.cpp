/// @file vdb_io.cpp
/// @brief OpenVDB level-set I/O (our bricks ↔ a FloatGrid) and OpenVDB's meshToLevelSet.
#include "sdfbake/vdb_io.h"

#include <openvdb/openvdb.h>
#include <openvdb/tools/MeshToVolume.h>
#include <openvdb/tools/Prune.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>
#include <mutex>
#include <set>

namespace sdfbake {

namespace {

using openvdb::Coord;
using openvdb::CoordBBox;
using openvdb::FloatGrid;
using FloatLeaf = FloatGrid::TreeType::LeafNodeType;

constexpr int kBrickVolume = kBrickSamples * kBrickSamples * kBrickSamples;  // 729
constexpr int kNodeSlots = kTileBricks * kTileBricks * kTileBricks;          // 512
constexpr int kTileCells = kBrickCells * kTileBricks;                        // 64

double now_seconds() {
    using clock = std::chrono::steady_clock;
    return std::chrono::duration<double>(clock::now().time_since_epoch()).count();
}

[[noreturn]] void fail(const std::string& path, const std::string& problem) {
    throw VdbError(path + ": " + problem);
}

/// Metadata names that OpenVDB itself writes on a grid; a user key must not shadow them.
bool is_reserved_meta_name(const std::string& name) {
    static const std::set<std::string> reserved = {
        FloatGrid::META_GRID_CLASS,         FloatGrid::META_GRID_CREATOR,
        FloatGrid::META_GRID_NAME,          FloatGrid::META_SAVE_HALF_FLOAT,
        FloatGrid::META_IS_LOCAL_SPACE,     FloatGrid::META_VECTOR_TYPE,
        FloatGrid::META_FILE_BBOX_MIN,      FloatGrid::META_FILE_BBOX_MAX,
        FloatGrid::META_FILE_COMPRESSION,   FloatGrid::META_FILE_MEM_BYTES,
        FloatGrid::META_FILE_VOXEL_COUNT,   FloatGrid::META_FILE_DELAYED_LOAD,
    };
    return reserved.count(name) > 0;
}

/// Index lookups into a GridView in brick coordinates (bx, by, bz), 0 <= b < N / 8.
struct BrickLookup {
    const GridView& g;
    int bricks_per_axis;

    explicit BrickLookup(const GridView& view)
        : g(view), bricks_per_axis(view.resolution / kBrickCells) {}

    bool in_range(int bx, int by, int bz) const {
        return bx >= 0 && by >= 0 && bz >= 0 && bx < bricks_per_axis && by < bricks_per_axis &&
               bz < bricks_per_axis;
    }
    int64_t tile_linear(int bx, int by, int bz) const {
        const int64_t t = g.tiles;
        return (int64_t(bx / kTileBricks) * t + by / kTileBricks) * t + bz / kTileBricks;
    }
    static int slot(int bx, int by, int bz) {
        return ((bx % kTileBricks) * kTileBricks + by % kTileBricks) * kTileBricks +
               bz % kTileBricks;
    }
    /// Brick index, or -1 when the brick is far field (or outside the grid).
    int32_t brick(int bx, int by, int bz) const {
        if (!in_range(bx, by, bz)) return -1;
        const int32_t node = g.tile_child[tile_linear(bx, by, bz)];
        if (node < 0) return -1;
        return g.node_child[int64_t(node) * kNodeSlots + slot(bx, by, bz)];
    }
    /// Sign (+1 / -1) of the far field over a brick that is not stored; +1 outside the grid.
    float far_sign(int bx, int by, int bz) const {
        if (!in_range(bx, by, bz)) return 1.0f;
        const int64_t t = tile_linear(bx, by, bz);
        const int32_t node = g.tile_child[t];
        const float v = node < 0 ? g.tile_value[t]
                                 : half_to_float(g.node_value[int64_t(node) * kNodeSlots +
                                                              slot(bx, by, bz)]);
        return std::signbit(v) ? -1.0f : 1.0f;
    }
    /// Dequantized sample (a, b, c), 0..8 each, of brick `index`: d = offset + scale * q.
    float sample(int32_t index, int a, int b, int c) const {
        const int64_t at = int64_t(index) * kBrickVolume + (a * kBrickSamples + b) * kBrickSamples + c;
        const float q = g.bits == 8 ? float(static_cast<const uint8_t*>(g.brick_data)[at])
                                    : float(static_cast<const uint16_t*>(g.brick_data)[at]);
        return g.brick_offset[index] + g.brick_scale[index] * q;
    }
};

openvdb::math::Transform::Ptr sample_transform(double voxel_size, const double origin[3]) {
    auto xform = openvdb::math::Transform::createLinearTransform(voxel_size);
    xform->postTranslate(openvdb::Vec3d(origin[0], origin[1], origin[2]));
    return xform;
}

void write_grid_file(const std::string& path, FloatGrid::Ptr grid) {
    try {
        openvdb::io::File file(path);
        uint32_t compression = openvdb::io::COMPRESS_ACTIVE_MASK;
        if (openvdb::io::Archive::hasBloscCompression())
            compression |= openvdb::io::COMPRESS_BLOSC;
        else if (openvdb::io::Archive::hasZLibCompression())
            compression |= openvdb::io::COMPRESS_ZIP;
        file.setCompression(compression);
        openvdb::GridPtrVec grids{grid};
        file.write(grids);
        file.close();
    } catch (const openvdb::Exception& e) {
        fail(path, std::string("cannot write the VDB file: ") + e.what());
    }
}

/// Opens `path` and reads its first FloatGrid (or the one named `grid_name`).
FloatGrid::Ptr open_float_grid(const std::string& path, const std::string& grid_name) {
    ensure_openvdb_initialized();
    std::error_code ec;
    if (!std::filesystem::is_regular_file(path, ec)) fail(path, "no such file");
    try {
        openvdb::io::File file(path);
        file.open(false);
        openvdb::GridPtrVecPtr headers = file.readAllGridMetadata();
        std::string chosen;
        bool found = false;
        std::string seen;
        for (const auto& header : *headers) {
            if (!seen.empty()) seen += ", ";
            seen += "'" + header->getName() + "' (" + header->valueType() + ")";
            if (found) continue;
            const bool name_ok = grid_name.empty() || header->getName() == grid_name;
            if (name_ok && header->isType<FloatGrid>()) {
                chosen = header->getName();
                found = true;
            } else if (name_ok && !grid_name.empty()) {
                fail(path, "grid '" + grid_name + "' holds " + header->valueType() +
                               " values, not float (a level set is a float grid)");
            }
        }
        if (!found) {
            if (seen.empty()) seen = "none";
            fail(path, grid_name.empty()
                           ? "no float grid in the file (grids: " + seen + ")"
                           : "no grid named '" + grid_name + "' (grids: " + seen + ")");
        }
        FloatGrid::Ptr grid = openvdb::gridPtrCast<FloatGrid>(file.readGrid(chosen));
        file.close();
        if (!grid) fail(path, "grid '" + chosen + "' could not be read as a float grid");
        return grid;
    } catch (const openvdb::Exception& e) {
        fail(path, std::string("cannot read the VDB file: ") + e.what());
    }
}

/// Voxel size and translation of an axis-aligned, uniform-scale linear transform.
void uniform_axis_aligned(const std::string& path, const openvdb::math::Transform& xform,
                          double& voxel_size, openvdb::Vec3d& translation) {
    if (!xform.isLinear())
        fail(path, "the grid's transform is not linear (frustum or non-linear maps are not "
                   "supported: our format needs uniform, axis-aligned voxels)");
    // OpenVDB's row-vector convention: world = [i j k 1] * M.
    const openvdb::Mat4d m = xform.baseMap()->getAffineMap()->getMat4();
    const double h = m(0, 0);
    const double tol = 1e-6 * std::abs(h);
    bool ok = h > 0 && std::isfinite(h);
    for (int r = 0; r < 3 && ok; ++r)
        for (int c = 0; c < 3 && ok; ++c)
            ok = std::abs(m(r, c) - (r == c ? h : 0.0)) <= tol;
    if (!ok)
        fail(path, "the grid's transform is not a uniform, axis-aligned scale (rotation, shear "
                   "or non-uniform voxels): our format needs uniform, axis-aligned voxels");
    voxel_size = h;
    translation = openvdb::Vec3d(m(3, 0), m(3, 1), m(3, 2));
}

std::map<std::string, std::string> grid_metadata(const FloatGrid& grid) {
    std::map<std::string, std::string> out;
    for (auto it = grid.beginMeta(); it != grid.endMeta(); ++it)
        if (it->second) out[it->first] = it->second->str();
    return out;
}

int floor_div(int a, int b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }

}  // namespace

std::string openvdb_version() { return openvdb::getLibraryVersionString(); }

void ensure_openvdb_initialized() {
    static std::once_flag once;
    std::call_once(once, [] { openvdb::initialize(); });
}

// ---- write ---------------------------------------------------------------------------------

VdbStats write_level_set(const std::string& path, const GridView& g, double background_voxels,
                         const std::map<std::string, std::string>& metadata) {
    ensure_openvdb_initialized();
    const double t0 = now_seconds();
    const std::string problem = g.validate();
    if (!problem.empty()) fail(path, "inconsistent grid: " + problem);
    if (!(background_voxels > 0) || !std::isfinite(background_voxels))
        fail(path, "background_voxels must be positive");
    for (const auto& kv : metadata)
        if (is_reserved_meta_name(kv.first))
            fail(path, "metadata name '" + kv.first + "' is reserved by OpenVDB");

    const float bg = float(background_voxels * g.voxel_size);
    const int n = g.resolution;
    const int bricks = n / kBrickCells;
    const BrickLookup look(g);

    FloatGrid::Ptr grid = FloatGrid::create(bg);
    grid->setGridClass(openvdb::GRID_LEVEL_SET);
    grid->setName("sdf");
    grid->setTransform(sample_transform(g.voxel_size, g.origin));
    grid->setSaveFloatAsHalf(true);
    auto& tree = grid->tree();

    // Far field: the tree's background (+bg) already covers the outside; inside regions get
    // -bg tiles, a far tile over its 64³ samples, a far brick over its 8³ (sample N, which no
    // brick owns, stays outside unless a stored brick's apron sets it below).
    auto clip = [n](int v) { return std::min(v, n); };
    for (int tx = 0; tx < g.tiles; ++tx)
        for (int ty = 0; ty < g.tiles; ++ty)
            for (int tz = 0; tz < g.tiles; ++tz) {
                const int64_t t = (int64_t(tx) * g.tiles + ty) * g.tiles + tz;
                const int32_t node = g.tile_child[t];
                if (node < 0) {
                    if (!std::signbit(g.tile_value[t])) continue;
                    const Coord lo(tx * kTileCells, ty * kTileCells, tz * kTileCells);
                    const Coord hi(clip(lo.x() + kTileCells - 1), clip(lo.y() + kTileCells - 1),
                                   clip(lo.z() + kTileCells - 1));
                    tree.sparseFill(CoordBBox(lo, hi), -bg, false);
                    continue;
                }
                for (int s = 0; s < kNodeSlots; ++s) {
                    const int bx = tx * kTileBricks + s / 64, by = ty * kTileBricks + (s / 8) % 8,
                              bz = tz * kTileBricks + s % 8;
                    if (!look.in_range(bx, by, bz)) continue;
                    if (g.node_child[int64_t(node) * kNodeSlots + s] >= 0) continue;
                    if (look.far_sign(bx, by, bz) > 0) continue;
                    const Coord lo(bx * kBrickCells, by * kBrickCells, bz * kBrickCells);
                    const Coord hi(clip(lo.x() + kBrickCells - 1), clip(lo.y() + kBrickCells - 1),
                                   clip(lo.z() + kBrickCells - 1));
                    tree.sparseFill(CoordBBox(lo, hi), -bg, false);
                }
            }

    // Leaves: VDB leaf L holds samples 8L .. 8L + 7, i.e. the interior of our brick L, plus
    // the apron samples of bricks L - e (e in {0, 1}³) when brick L itself is not stored.
    const int64_t side = bricks + 1;  // leaf coordinates 0 .. B (leaf B holds sample N)
    std::vector<int64_t> leaf_keys;
    leaf_keys.reserve(size_t(g.n_bricks) * 2);
    for (int64_t t = 0; t < int64_t(g.tiles) * g.tiles * g.tiles; ++t) {
        const int32_t node = g.tile_child[t];
        if (node < 0) continue;
        const int tx = int(t / (int64_t(g.tiles) * g.tiles)), ty = int((t / g.tiles) % g.tiles),
                  tz = int(t % g.tiles);
        for (int s = 0; s < kNodeSlots; ++s) {
            if (g.node_child[int64_t(node) * kNodeSlots + s] < 0) continue;
            const int bx = tx * kTileBricks + s / 64, by = ty * kTileBricks + (s / 8) % 8,
                      bz = tz * kTileBricks + s % 8;
            for (int e = 0; e < 8; ++e)
                leaf_keys.push_back(((bx + (e >> 2)) * side + by + ((e >> 1) & 1)) * side + bz +
                                    (e & 1));
        }
    }
    std::sort(leaf_keys.begin(), leaf_keys.end());
    leaf_keys.erase(std::unique(leaf_keys.begin(), leaf_keys.end()), leaf_keys.end());

    std::vector<FloatLeaf*> leaves(leaf_keys.size(), nullptr);
    tbb::parallel_for(tbb::blocked_range<size_t>(0, leaf_keys.size()), [&](const auto& range) {
        for (size_t li = range.begin(); li != range.end(); ++li) {
            const int64_t key = leaf_keys[li];
            const int lx = int(key / (side * side)), ly = int((key / side) % side),
                      lz = int(key % side);
            const float outside_sign = look.brick(lx, ly, lz) >= 0 ? 1.0f : look.far_sign(lx, ly, lz);
            auto* leaf = new FloatLeaf(Coord(lx * 8, ly * 8, lz * 8), outside_sign * bg, false);
            for (int a = 0; a < 8; ++a)
                for (int b = 0; b < 8; ++b)
                    for (int c = 0; c < 8; ++c) {
                        const int local[3] = {a, b, c};
                        const int sample[3] = {lx * 8 + a, ly * 8 + b, lz * 8 + c};
                        if (sample[0] > n || sample[1] > n || sample[2] > n) continue;
                        bool have = false;
                        float d = 0;
                        for (int e = 0; e < 8 && !have; ++e) {
                            const int step[3] = {e >> 2, (e >> 1) & 1, e & 1};
                            bool usable = true;
                            for (int ax = 0; ax < 3; ++ax)
                                if (step[ax] && local[ax] != 0) usable = false;
                            if (!usable) continue;
                            const int32_t idx = look.brick(lx - step[0], ly - step[1], lz - step[2]);
                            if (idx < 0) continue;
                            d = look.sample(idx, a + 8 * step[0], b + 8 * step[1], c + 8 * step[2]);
                            have = true;
                        }
                        if (!have || !std::isfinite(d)) continue;
                        const openvdb::Index offset = FloatLeaf::coordToOffset(
                            Coord(sample[0], sample[1], sample[2]));
                        if (std::abs(d) < bg)
                            leaf->setValueOn(offset, d);
                        else
                            leaf->setValueOff(offset, std::signbit(d) ? -bg : bg);
                    }
            leaves[li] = leaf;
        }
    });
    for (FloatLeaf* leaf : leaves) tree.addLeaf(leaf);
    // Leaves with no active voxel collapse into ±bg tiles (their inactive sign).
    openvdb::tools::pruneLevelSet(tree);

    for (const auto& kv : metadata) grid->insertMeta(kv.first, openvdb::StringMetadata(kv.second));

    VdbStats stats;
    stats.active_voxels = int64_t(tree.activeVoxelCount());
    stats.leaf_count = int64_t(tree.leafCount());
    const double t1 = now_seconds();
    stats.seconds = t1 - t0;
    write_grid_file(path, grid);
    stats.write_seconds = now_seconds() - t1;
    return stats;
}

// ---- read ----------------------------------------------------------------------------------

LevelSetArrays read_level_set(const std::string& path, const std::string& grid_name) {
    FloatGrid::Ptr grid = open_float_grid(path, grid_name);
    if (grid->getGridClass() != openvdb::GRID_LEVEL_SET)
        fail(path, "grid '" + grid->getName() + "' is a " +
                       openvdb::GridBase::gridClassToString(grid->getGridClass()) +
                       ", not a level set (a signed distance field is needed)");
    double h = 0;
    openvdb::Vec3d translation;
    uniform_axis_aligned(path, grid->transform(), h, translation);
    auto& tree = grid->tree();
    if (tree.activeTileCount() > 0) tree.voxelizeActiveTiles();
    const CoordBBox bbox = grid->evalActiveVoxelBoundingBox();
    if (bbox.empty() || tree.activeVoxelCount() == 0)
        fail(path, "grid '" + grid->getName() + "' has no active voxels (an empty level set)");
    const float bg = grid->background();
    if (!(bg > 0) || !std::isfinite(bg))
        fail(path, "grid '" + grid->getName() + "' has a non-positive background; a level set "
                   "needs background = the narrow band's half-width in world units");

    LevelSetArrays out;
    out.grid_name = grid->getName();
    out.metadata = grid_metadata(*grid);
    out.voxel_size = h;
    out.background = bg;
    out.far_bound = std::max(0.0, double(bg) - 0.5 * std::sqrt(3.0) * h);
    out.active_voxels = int64_t(tree.activeVoxelCount());

    // At least one margin voxel below the bbox, floored to 8 so bricks align with VDB leaves.
    const Coord offset(floor_div(bbox.min().x() - 1, 8) * 8, floor_div(bbox.min().y() - 1, 8) * 8,
                       floor_div(bbox.min().z() - 1, 8) * 8);
    const int extent = std::max({bbox.max().x() - offset.x(), bbox.max().y() - offset.y(),
                                 bbox.max().z() - offset.z()}) + 2;
    const int n = (extent + kBrickCells - 1) / kBrickCells * kBrickCells;
    const int bricks = n / kBrickCells;
    const int tiles = (bricks + kTileBricks - 1) / kTileBricks;
    out.resolution = n;
    out.tiles = tiles;
    out.index_offset = {offset.x(), offset.y(), offset.z()};
    for (int ax = 0; ax < 3; ++ax) out.origin[ax] = translation[ax] + h * offset[ax];

    // Candidate bricks: each active leaf's brick and the bricks whose apron reaches into it.
    std::vector<int64_t> candidates;
    candidates.reserve(tree.leafCount() * 2);
    for (auto leaf = tree.cbeginLeaf(); leaf; ++leaf) {
        if (leaf->onVoxelCount() == 0) continue;
        const Coord b = (leaf->origin() - offset) >> 3;
        for (int e = 0; e < 8; ++e) {
            const int bx = b.x() - (e >> 2), by = b.y() - ((e >> 1) & 1), bz = b.z() - (e & 1);
            if (bx < 0 || by < 0 || bz < 0 || bx >= bricks || by >= bricks || bz >= bricks)
                continue;
            // Key orders bricks by tile (x, y, z), then by slot (x, y, z) inside the tile.
            const int64_t tile = (int64_t(bx / 8) * tiles + by / 8) * tiles + bz / 8;
            candidates.push_back(tile * kNodeSlots + BrickLookup::slot(bx, by, bz));
        }
    }
    std::sort(candidates.begin(), candidates.end());
    candidates.erase(std::unique(candidates.begin(), candidates.end()), candidates.end());
    auto brick_of_key = [tiles](int64_t key, int& bx, int& by, int& bz) {
        const int64_t tile = key / kNodeSlots;
        const int s = int(key % kNodeSlots);
        bx = int(tile / (int64_t(tiles) * tiles)) * 8 + s / 64;
        by = int((tile / tiles) % tiles) * 8 + (s / 8) % 8;
        bz = int(tile % tiles) * 8 + s % 8;
    };

    std::vector<float> values(candidates.size() * kBrickVolume);
    std::vector<uint8_t> keep(candidates.size(), 0);
    tbb::parallel_for(tbb::blocked_range<size_t>(0, candidates.size()), [&](const auto& range) {
        auto acc = grid->getConstAccessor();
        for (size_t ci = range.begin(); ci != range.end(); ++ci) {
            int bx, by, bz;
            brick_of_key(candidates[ci], bx, by, bz);
            const Coord base = offset + Coord(bx * 8, by * 8, bz * 8);
            float* v = values.data() + ci * kBrickVolume;
            bool any_active = false;
            for (int a = 0; a < kBrickSamples; ++a)
                for (int b = 0; b < kBrickSamples; ++b)
                    for (int c = 0; c < kBrickSamples; ++c) {
                        const Coord ijk = base + Coord(a, b, c);
                        *v++ = acc.getValue(ijk);
                        any_active = any_active || acc.isValueOn(ijk);
                    }
            keep[ci] = any_active;
        }
    });

    // Far signs of every brick: the sign at its centre sample (inactive values are ±bg).
    const int64_t n_tiles = int64_t(tiles) * tiles * tiles;
    std::vector<int8_t> slot_sign(size_t(n_tiles) * kNodeSlots, 1);
    std::vector<uint8_t> tile_has_brick(size_t(n_tiles), 0);
    for (size_t ci = 0; ci < candidates.size(); ++ci)
        if (keep[ci]) tile_has_brick[size_t(candidates[ci] / kNodeSlots)] = 1;
    std::vector<uint8_t> tile_is_node(size_t(n_tiles), 0);
    tbb::parallel_for(tbb::blocked_range<int64_t>(0, n_tiles), [&](const auto& range) {
        auto acc = grid->getConstAccessor();
        for (int64_t t = range.begin(); t != range.end(); ++t) {
            bool neg = false, pos = false, clipped = false;
            for (int s = 0; s < kNodeSlots; ++s) {
                int bx, by, bz;
                brick_of_key(t * kNodeSlots + s, bx, by, bz);
                if (bx >= bricks || by >= bricks || bz >= bricks) {
                    clipped = true;
                    continue;
                }
                const float v = acc.getValue(offset + Coord(bx * 8 + 4, by * 8 + 4, bz * 8 + 4));
                const int8_t sign = std::signbit(v) ? -1 : 1;
                slot_sign[size_t(t) * kNodeSlots + s] = sign;
                (sign < 0 ? neg : pos) = true;
            }
            // A far tile needs one sign; bricks past the grid edge must read +inf (a node).
            tile_is_node[size_t(t)] = tile_has_brick[size_t(t)] || (neg && pos) || (neg && clipped);
        }
    });

    const float far = float(out.far_bound);
    out.tile_child.assign(size_t(n_tiles), -1);
    out.tile_value.assign(size_t(n_tiles), 0.0f);
    std::vector<int32_t> node_of_tile(size_t(n_tiles), -1);
    for (int64_t t = 0; t < n_tiles; ++t) {
        if (tile_is_node[size_t(t)]) {
            node_of_tile[size_t(t)] = out.n_nodes;
            out.tile_child[size_t(t)] = out.n_nodes++;
            out.node_coord.push_back(int32_t(t / (int64_t(tiles) * tiles)));
            out.node_coord.push_back(int32_t((t / tiles) % tiles));
            out.node_coord.push_back(int32_t(t % tiles));
        } else {
            out.tile_value[size_t(t)] = slot_sign[size_t(t) * kNodeSlots] * far;
        }
    }
    out.node_child.assign(size_t(out.n_nodes) * kNodeSlots, -1);
    out.node_value.assign(size_t(out.n_nodes) * kNodeSlots, 0.0f);
    for (int64_t t = 0; t < n_tiles; ++t) {
        const int32_t node = node_of_tile[size_t(t)];
        if (node < 0) continue;
        for (int s = 0; s < kNodeSlots; ++s) {
            int bx, by, bz;
            brick_of_key(t * kNodeSlots + s, bx, by, bz);
            const bool outside = bx >= bricks || by >= bricks || bz >= bricks;
            out.node_value[size_t(node) * kNodeSlots + s] =
                outside ? std::numeric_limits<float>::infinity()
                        : slot_sign[size_t(t) * kNodeSlots + s] * far;
        }
    }
    // Candidates are sorted by (tile, slot), i.e. node order then x, y, z: the brick order.
    size_t n_kept = 0;
    for (uint8_t k : keep) n_kept += k;
    out.brick_values.resize(n_kept * kBrickVolume);
    for (size_t ci = 0; ci < candidates.size(); ++ci) {
        if (!keep[ci]) continue;
        const int64_t t = candidates[ci] / kNodeSlots;
        const int s = int(candidates[ci] % kNodeSlots);
        const size_t slot = size_t(node_of_tile[size_t(t)]) * kNodeSlots + s;
        out.node_child[slot] = out.n_bricks;
        out.node_value[slot] = 0.0f;
        std::copy_n(values.data() + ci * kBrickVolume, kBrickVolume,
                    out.brick_values.data() + size_t(out.n_bricks) * kBrickVolume);
        ++out.n_bricks;
    }
    return out;
}

// ---- inspection ----------------------------------------------------------------------------

VdbInfo inspect_level_set(const std::string& path, const std::string& grid_name) {
    FloatGrid::Ptr grid = open_float_grid(path, grid_name);
    VdbInfo info;
    info.grid_name = grid->getName();
    info.grid_class = openvdb::GridBase::gridClassToString(grid->getGridClass());
    info.value_type = grid->valueType();
    info.save_float_as_half = grid->saveFloatAsHalf();
    info.background = grid->background();
    info.active_voxels = int64_t(grid->tree().activeVoxelCount());
    info.leaf_count = int64_t(grid->tree().leafCount());
    const CoordBBox bbox = grid->evalActiveVoxelBoundingBox();
    for (int ax = 0; ax < 3; ++ax) {
        info.active_bbox[ax] = bbox.min()[ax];
        info.active_bbox[3 + ax] = bbox.max()[ax];
    }
    if (grid->transform().isLinear()) {
        const openvdb::Mat4d m = grid->transform().baseMap()->getAffineMap()->getMat4();
        for (int r = 0; r < 4; ++r)
            for (int c = 0; c < 4; ++c) info.index_to_world[r * 4 + c] = m(c, r);  // transpose
    } else {
        std::fill(info.index_to_world.begin(), info.index_to_world.end(),
                  std::numeric_limits<double>::quiet_NaN());
    }
    info.metadata = grid_metadata(*grid);
    return info;
}

void probe_level_set(const std::string& path, const std::string& grid_name, const int32_t* ijk,
                     int64_t n, float* values, uint8_t* active, double* world) {
    FloatGrid::Ptr grid = open_float_grid(path, grid_name);
    tbb::parallel_for(tbb::blocked_range<int64_t>(0, n), [&](const auto& range) {
        auto acc = grid->getConstAccessor();
        for (int64_t p = range.begin(); p != range.end(); ++p) {
            const Coord c(ijk[3 * p], ijk[3 * p + 1], ijk[3 * p + 2]);
            values[p] = acc.getValue(c);
            active[p] = acc.isValueOn(c);
            const openvdb::Vec3d w = grid->indexToWorld(c);
            for (int ax = 0; ax < 3; ++ax) world[3 * p + ax] = w[ax];
        }
    });
}

// ---- OpenVDB's mesh → level set ------------------------------------------------------------

VdbStats mesh_to_level_set(const MeshView& mesh, double voxel_size, double half_width_voxels,
                           const std::string& path) {
    ensure_openvdb_initialized();
    const std::string where = path.empty() ? std::string("mesh_to_level_set") : path;
    if (!(voxel_size > 0) || !std::isfinite(voxel_size)) fail(where, "voxel_size must be positive");
    if (!(half_width_voxels >= 1) || !std::isfinite(half_width_voxels))
        fail(where, "half_width_voxels must be at least 1");
    std::vector<openvdb::Vec3s> points(size_t(mesh.n_vertices));
    std::vector<openvdb::Vec3I> triangles(size_t(mesh.n_faces));
    for (int64_t v = 0; v < mesh.n_vertices; ++v)
        for (int ax = 0; ax < 3; ++ax)
            points[size_t(v)][ax] =
                mesh.vertices_double ? float(static_cast<const double*>(mesh.vertices)[3 * v + ax])
                                     : static_cast<const float*>(mesh.vertices)[3 * v + ax];
    for (int64_t f = 0; f < mesh.n_faces; ++f)
        for (int ax = 0; ax < 3; ++ax) {
            const int64_t i = mesh.faces_int64 ? static_cast<const int64_t*>(mesh.faces)[3 * f + ax]
                                               : static_cast<const int32_t*>(mesh.faces)[3 * f + ax];
            if (i < 0 || i >= mesh.n_vertices)
                fail(where, "face " + std::to_string(f) + " has vertex index " + std::to_string(i) +
                                " outside [0, " + std::to_string(mesh.n_vertices) + ")");
            triangles[size_t(f)][ax] = openvdb::Index32(i);
        }
    const auto xform = openvdb::math::Transform::createLinearTransform(voxel_size);
    const double t0 = now_seconds();
    FloatGrid::Ptr grid =
        openvdb::tools::meshToLevelSet<FloatGrid>(*xform, points, triangles, float(half_width_voxels));
    VdbStats stats;
    stats.seconds = now_seconds() - t0;
    stats.active_voxels = int64_t(grid->tree().activeVoxelCount());
    stats.leaf_count = int64_t(grid->tree().leafCount());
    if (!path.empty()) {
        grid->setName("sdf");
        grid->setSaveFloatAsHalf(true);
        const double t1 = now_seconds();
        write_grid_file(path, grid);
        stats.write_seconds = now_seconds() - t1;
    }
    return stats;
}

// ---- test fixtures -------------------------------------------------------------------------

void write_test_fixture(const std::string& path, const std::string& kind) {
    ensure_openvdb_initialized();
    openvdb::GridPtrVec grids;
    if (kind == "int") {
        auto grid = openvdb::Int32Grid::create(0);
        grid->setName("labels");
        grid->tree().setValue(Coord(1, 2, 3), 7);
        grids.push_back(grid);
    } else if (kind == "fog" || kind == "rotated") {
        auto grid = FloatGrid::create(kind == "fog" ? 0.0f : 3.0f);
        grid->setName(kind == "fog" ? "density" : "sdf");
        grid->setGridClass(kind == "fog" ? openvdb::GRID_FOG_VOLUME : openvdb::GRID_LEVEL_SET);
        if (kind == "rotated") {
            auto xform = openvdb::math::Transform::createLinearTransform(0.5);
            xform->postRotate(0.3, openvdb::math::Z_AXIS);
            grid->setTransform(xform);
        }
        grid->tree().setValue(Coord(1, 2, 3), 0.5f);
        grids.push_back(grid);
    } else {
        fail(path, "unknown fixture kind '" + kind + "' (fog, int, rotated)");
    }
    try {
        openvdb::io::File file(path);
        file.write(grids);
        file.close();
    } catch (const openvdb::Exception& e) {
        fail(path, std::string("cannot write the VDB file: ") + e.what());
    }
}

}  // namespace sdfbake
