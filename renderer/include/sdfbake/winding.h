/// @file winding.h
/// @brief Generalized winding number of a triangle soup: exact solid angles near the query,
///        dipole far field (Barill et al. 2018, "Fast Winding Numbers for Soups and Clouds").
///
/// @details `WindingTree` is a bounding-volume hierarchy over the faces. Each node keeps its
/// area vector N = Σ ½ (b − a) × (c − a), its area-weighted centroid c and the radius r of the
/// ball about c that holds its vertices. A query at p takes a node's far-field term
/// N · (c − p) / (4π |c − p|³) when |c − p| > β r and descends otherwise; leaves are summed
/// exactly (van Oosterom–Strackee solid angles). The far-field term carries the expansion to
/// second order: + (tr M / |r|³ − 3 rᵀ M r / |r|⁵) / 4π with r = c − p and M the node's
/// moment Σ A_t ⊗ (c_t − c) (exact for flat faces, whose first moments are their centroids). w ≈ 1 inside a closed, outward-oriented mesh,
/// 0 outside; it varies smoothly near holes and counts overlaps (2 inside two shells).
/// Positions are in whatever units the caller builds the tree in (the bake uses voxels).
#pragma once

#include <cstdint>
#include <vector>

namespace sdfbake {

/// Solid angle of triangle (a, b, c) seen from p, divided by 4π (signed: positive behind a
/// counter-clockwise face). Exact up to rounding; 0 for a degenerate triangle.
double triangle_winding(const double a[3], const double b[3], const double c[3], const double p[3]);

class WindingTree {
public:
    /// V: (nv, 3) positions, F: (nf, 3) vertex indices (checked by the caller).
    WindingTree(const double* V, const int64_t* F, int64_t nf);

    /// Generalized winding number at p. Smaller β is faster and less accurate (the errors
    /// tests/test_bake.py measures against libigl's exact winding number are in docs/BAKE.md);
    /// `exact` sums every face (β → ∞).
    double winding(const double p[3], double beta) const;
    double exact(const double p[3]) const;
    int64_t faces() const { return int64_t(tri_.size() / 9); }

private:
    struct Node {
        double c[3];      // area-weighted centroid
        double n[3];      // area vector
        double m[9];      // second moment Σ_t A_t ⊗ (c_t − c), row-major (A_t: face area vector)
        double r2;        // squared radius of the ball about c holding the node's vertices
        int32_t first;    // first face in tri_ (faces of a subtree are contiguous)
        int32_t count;    // faces in the subtree
        int32_t left = -1, right = -1;  // children; −1 for a leaf
    };
    int build(int first, int count, std::vector<int32_t>& order, const std::vector<double>& centroid);
    void moments(int id);
    std::vector<Node> nodes_;
    std::vector<double> tri_;  // (nf, 3 vertices, 3) in leaf order
};

}  // namespace sdfbake
