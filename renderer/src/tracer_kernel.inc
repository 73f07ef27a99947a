/// @file tracer_kernel.inc
/// @brief The tracer itself (class Tracer and render_kernel), included by tracer.cpp once per
/// instruction set: in namespace kernel_baseline as compiled, and in kernel_x86_64_v3 under
/// `#pragma GCC target` (AVX2, BMI1/2, LZCNT, POPCNT: VEX encodings and flag-free shifts; no
/// FMA, so both produce the same floats). Everything it uses from outside (the Sampler, the
/// brick map, the per-brick tables) is defined before the includes; small inline helpers get
/// inlined and compiled for the including instruction set. Not a header: no include guard.

namespace {

class Tracer {
public:
    Tracer(const GridView& g, const Camera& cam, const RenderOptions& opt, TraceCache* cache)
        : s_(g), g_(g), cam_(cam), rg_(cam), opt_(opt), n_(float(g.resolution)) {
        h_ = g.voxel_size;
        offset_ = float(opt.offset / h_);
        // A point q of the rendered surface has d(q) − offset ≤ spread + quantization error.
        e_max_ = kSqrtHalf3 + s_.max_quant_error();
        Vec3 f, r, u;
        camera_basis(cam, f, r, u);
        fwd_[0] = float(f.x), fwd_[1] = float(f.y), fwd_[2] = float(f.z);
        init_ray_tables();
        if (cam.orthographic) {
            footprint0_ = float(cam.ortho_height / cam.height / h_);
            footprint_slope_ = 0;
        } else {
            footprint0_ = 0;
            footprint_slope_ = float(2 * std::tan(cam.fov_deg * M_PI / 360.0) / cam.height);
        }
        map_ = cached_brick_map(g, offset_, e_max_);
        nb_ = map_->nb;
        brick_ = map_->brick.data(), clear_ = map_->clear.data(), tile_clear_ = map_->tile_clear.data();
        boundary_clearance_ = compute_boundary_clearance();
        table_ = cache ? cache->state().table(g, offset_) : std::make_shared<BrickTable>(g.n_bricks, offset_);
        mask_ = table_->mask, info_ = table_->info, stamp_ = table_->stamp;
        brick_bytes_ = 729 * size_t(g.bits / 8);
        // Largest centre-ray parameter at which the frustum can still meet the domain.
        double eye_v[3];
        for (int a = 0; a < 3; ++a) eye_v[a] = (cam.eye[a] - g.origin[a]) / h_;
        t_far_ = 0;
        for (int i = 0; i < 8; ++i) {
            const double corner[3] = {(i & 4) ? n_ : 0.0, (i & 2) ? n_ : 0.0, (i & 1) ? n_ : 0.0};
            const double e[3] = {corner[0] - eye_v[0], corner[1] - eye_v[1], corner[2] - eye_v[2]};
            const double t = cam.orthographic ? e[0] * f.x + e[1] * f.y + e[2] * f.z
                                              : std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
            t_far_ = std::max(t_far_, float(t));
        }
        t_far_ += 1;
    }

    void render_tile(int x0, int y0, int x1, int y1, TileCounters& tc) const {
        if (opt_.mode != TraceMode::Frustum) {
            for (int y = y0; y < y1; ++y)
                for (int x = x0; x < x1; ++x) trace_and_shade(x, y, 0.0f, tc);
        } else {
            frustum(x0, y0, x1, y1, 0.0f, tc);
        }
    }

private:
    // ---- rays -------------------------------------------------------------------------
    /// Pixel (px, py)'s centre ray in voxel units, float: RayGen::ray split into a per-column
    /// and a per-row term precomputed in double (init_ray_tables), summed and normalised in
    /// float. Differs from the double ray by a few ulps (≪ 0.01 voxel along the ray).
    void pixel_voxel_ray(int px, int py, float o[3], float d[3]) const {
        const float* cx = &ray_col_[3 * size_t(px)];
        const float* ry = &ray_row_[3 * size_t(py)];
        if (cam_.orthographic) {
            for (int a = 0; a < 3; ++a) o[a] = cx[a] + ry[a], d[a] = fwd_[a];
        } else {
            const float v0 = cx[0] + ry[0], v1 = cx[1] + ry[1], v2 = cx[2] + ry[2];
            const float inv = 1.0f / std::sqrt(v0 * v0 + v1 * v1 + v2 * v2);
            o[0] = eye_v_[0], o[1] = eye_v_[1], o[2] = eye_v_[2];
            d[0] = v0 * inv, d[1] = v1 * inv, d[2] = v2 * inv;
        }
    }

    /// Perspective: column x → k sx right, row y → fwd + k sy up (the unnormalised direction is
    /// their sum). Orthographic: column x → (half / h) sx right, row y → eye_v + (half / h) sy up
    /// (the origin is their sum), voxel units.
    void init_ray_tables() {
        const Camera& c = cam_;
        ray_col_.resize(3 * size_t(c.width));
        ray_row_.resize(3 * size_t(c.height));
        double ev[3];
        for (int a = 0; a < 3; ++a) ev[a] = (c.eye[a] - g_.origin[a]) / h_, eye_v_[a] = float(ev[a]);
        const double s = c.orthographic ? rg_.half / h_ : rg_.k;
        for (int x = 0; x < c.width; ++x) {
            const double sx = (2.0 * (x + 0.5) / c.width - 1.0) * rg_.aspect;
            for (int a = 0; a < 3; ++a) ray_col_[3 * size_t(x) + a] = float(s * sx * rg_.right[a]);
        }
        for (int y = 0; y < c.height; ++y) {
            const double sy = 1.0 - 2.0 * (y + 0.5) / c.height;
            for (int a = 0; a < 3; ++a)
                ray_row_[3 * size_t(y) + a] = float((c.orthographic ? ev[a] : rg_.fwd[a]) + s * sy * rg_.up[a]);
        }
    }

    /// The bounding cone (cone_of) of pixels [x0, x1) × [y0, y1) in voxel units: one double
    /// centre ray, and the corner pixels' angles to it from their image-plane coordinates
    /// (perspective) or their float origins (orthographic). The image-plane footprint of a cone
    /// around the centre ray is an ellipse (convex), so the corner rays bound every pixel ray in
    /// between; the bounds are rounded up by more than the float pixel rays' error.
    void voxel_cone(int x0, int y0, int x1, int y1, float oc[3], float dc[3], float& a0, float& k) const {
        double wo[3], wd[3];
        rg_.ray(0.5 * (x0 + x1), 0.5 * (y0 + y1), wo, wd);
        double co[3];
        for (int a = 0; a < 3; ++a) {
            co[a] = (wo[a] - g_.origin[a]) / h_;
            oc[a] = float(co[a]);
            dc[a] = float(wd[a]);
        }
        if (!cam_.orthographic) {
            // tan of the angle between a corner pixel's ray and the centre ray, in the camera's
            // orthonormal frame where a ray is (1, a, b) = fwd + a right + b up: |v × c| / (v · c)
            // with v × c = (a b0 − b a0, b − b0, a0 − a) — well conditioned for tiny angles, no
            // 3-D rays, one square root.
            const double W = cam_.width, H = cam_.height;
            auto ra = [&](double xs) { return rg_.k * (2.0 * xs / W - 1.0) * rg_.aspect; };
            auto rb = [&](double ys) { return rg_.k * (1.0 - 2.0 * ys / H); };
            const double ca = ra(0.5 * (x0 + x1)), cb = rb(0.5 * (y0 + y1));
            double t2 = 0;
            for (double xs : {x0 + 0.5, x1 - 0.5})
                for (double ys : {y0 + 0.5, y1 - 0.5}) {
                    const double ax = ra(xs), by = rb(ys);
                    const double c0 = ax * cb - by * ca, c1 = by - cb, c2 = ca - ax;
                    const double dot = std::max(1 + ax * ca + by * cb, 1e-6);
                    t2 = std::max(t2, (c0 * c0 + c1 * c1 + c2 * c2) / (dot * dot));
                }
            a0 = 0;
            k = float(std::sqrt(t2) * (1 + 1e-5) + 3e-7);  // + the float pixel rays' error (a few 1e-8)
            return;
        }
        // orthographic: parallel rays, a cylinder through the corner pixels' float origins
        double amax = 0;
        for (int x : {x0, x1 - 1})
            for (int y : {y0, y1 - 1}) {
                float o[3], d[3];
                pixel_voxel_ray(x, y, o, d);
                const double e0 = o[0] - co[0], e1 = o[1] - co[1], e2 = o[2] - co[2];
                amax = std::max(amax, e0 * e0 + e1 * e1 + e2 * e2);
            }
        const double tol = 4e-7 * (std::fabs(co[0]) + std::fabs(co[1]) + std::fabs(co[2]) + n_);
        a0 = float(std::sqrt(amax) * (1 + 1e-6) + tol);
        k = 0;
    }

    float footprint(float t) const { return footprint0_ + footprint_slope_ * t; }

    /// Clip the ray to the domain box [0, N]^3.
    /// inv: 1 / d per axis (inverse_direction).
    bool clip(const float o[3], const float d[3], const float inv[3], float& t0, float& t1) const {
        t0 = 0, t1 = kInf;
        for (int a = 0; a < 3; ++a) {
            if (std::fabs(d[a]) < 1e-12f) {
                if (o[a] < 0 || o[a] > n_) return false;
                continue;
            }
            float ta = (0 - o[a]) * inv[a], tb = (n_ - o[a]) * inv[a];
            if (ta > tb) std::swap(ta, tb);
            t0 = std::max(t0, ta);
            t1 = std::min(t1, tb);
        }
        return t0 <= t1;
    }

    /// Ray parameter where it leaves box [lo, hi] (the ray is inside it at t).
    static float exit_t(const float o[3], const float d[3], const float inv[3], const float lo[3], const float hi[3]) {
        float te = kInf;
        for (int a = 0; a < 3; ++a) {
            if (d[a] > 1e-12f) te = std::min(te, (hi[a] - o[a]) * inv[a]);
            else if (d[a] < -1e-12f) te = std::min(te, (lo[a] - o[a]) * inv[a]);
        }
        return te;
    }

    /// 1 / d per axis: the divisions that clipping, far-cell exits and the DDA share.
    static void inverse_direction(const float d[3], float inv[3]) {
        for (int a = 0; a < 3; ++a) inv[a] = 1.0f / d[a];
    }

    size_t cell_index(int bx, int by, int bz) const { return (size_t(bx) * nb_ + by) * nb_ + bz; }
    size_t tile_index(int bx, int by, int bz) const {
        return (size_t(bx >> 3) * g_.tiles + (by >> 3)) * g_.tiles + (bz >> 3);
    }

    // ---- conservative clearance (radius of a ball free of the rendered surface) ---------
    /// Cell of voxel point p, clamped into [0, N).
    void cell_of(const float p[3], int cell[3]) const {
        for (int a = 0; a < 3; ++a) cell[a] = clamped_cell(p[a], nb_ * 8 - 1);
    }

    static float inner_distance(const float p[3], const float lo[3], float size) {
        float inner = kInf;
        for (int a = 0; a < 3; ++a) inner = std::min(inner, std::min(p[a] - lo[a], lo[a] + size - p[a]));
        return std::max(inner, 0.0f);
    }

    float ball(const float p[3]) const {
        if (p[0] >= 0 && p[0] <= n_ && p[1] >= 0 && p[1] <= n_ && p[2] >= 0 && p[2] <= n_) return inside_ball(p);
        float out = 0;
        float pc[3];  // p projected onto the domain box
        for (int a = 0; a < 3; ++a) {
            const float e = std::max(-p[a], p[a] - n_);
            if (e > 0) out += e * e;
            pc[a] = std::min(std::max(p[a], 0.0f), n_);
        }
        if (out > 0) {
            // Projection onto a convex set: |p − q|² ≥ |p − pc|² + |pc − q|² for every domain
            // point q, and |pc − q| ≥ C(pc) for every surface point q.
            const float c = std::max(inside_ball(pc), boundary_clearance_);
            return std::sqrt(out + c * c);
        }
        return inside_ball(p);
    }

    /// Clearance of a point of the closed domain box.
    float inside_ball(const float p[3]) const {
        int cell[3];
        cell_of(p, cell);
        const int bx = cell[0] >> 3, by = cell[1] >> 3, bz = cell[2] >> 3;
        const size_t ci = cell_index(bx, by, bz);
        const int b = brick_[ci];
        const float base[3] = {float(bx * 8), float(by * 8), float(bz * 8)};
        if (b >= 0) return std::max(brick_clearance(b, base, p), 0.0f);
        const float c = clear_[ci];
        if (c < 0) return 0;  // inside the solid (or the offset swallows the bound)
        // The segment to a surface point first leaves the closed box, whose points all have
        // clearance ≥ c: |p − q| ≥ dist(p, ∂box) + c.
        float r = inner_distance(p, base, 8.0f) + c;
        const float tcl = tile_clear_[tile_index(bx, by, bz)];
        if (tcl >= 0) {
            const float tlo[3] = {float((bx >> 3) * 64), float((by >> 3) * 64), float((bz >> 3) * 64)};
            // Unclipped tile box: a segment to a surface point stays in the (convex) domain, so it
            // leaves the tile through a face inside the domain, which the 64³ box shares.
            r = std::max(r, inner_distance(p, tlo, 64.0f) + tcl);
        }
        return r;
    }

    /// Brick b's surface-cell mask (Sampler::surface_cells) and Lipschitz bound
    /// (Sampler::brick_gradient_bound), both filled on first use (tens of ns with SSE2);
    /// returns the bound.
    float fill(int b) const {
        const BrickInfo& e = info_[b];
        if (__builtin_expect(e.stamp.load(std::memory_order_acquire) == stamp_, 1)) {
            const uint32_t bits = e.lip_bits.load(std::memory_order_relaxed);
            float lip;
            std::memcpy(&lip, &bits, 4);
            return lip;
        }
        return fill_now(b);
    }
    /// fill's first use of brick b (out of line: the hot callers keep only the stamp check).
    __attribute__((noinline)) float fill_now(int b) const {
        BrickInfo& e = info_[b];
        uint64_t mask[8];
        s_.surface_cells(b, s_.brick_offset_voxels(b) - offset_, mask);
        for (int i = 0; i < 8; ++i) mask_[b].word[i].store(mask[i], std::memory_order_relaxed);
        const float lip = s_.brick_gradient_bound(b);
        uint32_t bits;
        std::memcpy(&bits, &lip, 4);
        e.lip_bits.store(bits, std::memory_order_relaxed);
        e.stamp.store(stamp_, std::memory_order_release);
        return lip;
    }
    const BrickMask& surface_cells(int b) const {
        fill(b);
        return mask_[b];
    }
    float lipschitz(int b) const { return fill(b); }

    /// The clearance of docs/TRACING.md with the brick's own Lipschitz bound (fast modes).
    float brick_clearance(int b, const float base[3], const float p[3]) const {
        return brick_clearance(b, base, p, lipschitz(b));
    }

    /// The same with the a-priori gradient bound √3 (1 + 2e) (1-Lipschitz samples): the plain
    /// sphere-tracing baseline, kept as it was so its query counts stay comparable.
    float brick_clearance_apriori(int b, const float base[3], const float p[3]) const {
        return brick_clearance(b, base, p, kSqrt3 * (1 + 2 * s_.brick_quant_error(b)));
    }

    /// Lower bound on the distance from p (in stored brick b, sample (0,0,0) at base) to the
    /// rendered surface, with gradient bound lip of the brick's interpolant.
    float brick_clearance(int b, const float base[3], const float p[3], float lip) const {
        int l[3];
        float f[3], c[8];
        for (int a = 0; a < 3; ++a) {
            const float x = std::min(std::max(p[a] - base[a], 0.0f), 8.0f);
            l[a] = std::min(int(x), 7);
            f[a] = x - float(l[a]);
        }
        s_.corners(b, l[0], l[1], l[2], c);
        const float v = interp(c, f) - offset_;
        const float e = s_.brick_quant_error(b);
        // (1) 1-Lipschitz d, the interpolant within spread + e of it, the surface within E.
        // (2) Inside one brick the interpolant itself is Lipschitz with constant lip (its partial
        // derivatives are blends of edge differences); valid for a surface point in this brick
        // (the segment stays in the convex box), and one outside is further than the box face.
        const float via_lipschitz = std::min(v / lip, inner_distance(p, base, 8.0f));
        // (1) is at most v − e − E (spread ≥ 0): skip its square root when it cannot win.
        const float via_d_max = v - e - e_max_;
        if (!(via_d_max > via_lipschitz)) return via_lipschitz;
        return std::max(via_d_max - corner_spread(f[0], f[1], f[2]), via_lipschitz);
    }

    float interp(const float c[8], const float f[3]) const {
        return opt_.interpolation == Interpolation::Trilinear ? trilinear(c, f[0], f[1], f[2])
                                                              : tetrahedral(c, f[0], f[1], f[2]);
    }

    /// Clearance of every point of the domain's boundary: the minimum over boundary cells.
    float compute_boundary_clearance() const {
        float best = kInf;
        for (int face = 0; face < 6 && best > 0; ++face) {
            const int axis = face / 2, side = face % 2;
            for (int i = 0; i < nb_ && best > 0; ++i)
                for (int j = 0; j < nb_ && best > 0; ++j) {
                    int bc[3];
                    bc[axis] = side ? nb_ - 1 : 0;
                    bc[(axis + 1) % 3] = i;
                    bc[(axis + 2) % 3] = j;
                    const size_t ci = cell_index(bc[0], bc[1], bc[2]);
                    best = std::min(best, brick_[ci] >= 0 ? 0.0f : std::max(clear_[ci], 0.0f));
                }
        }
        return best;
    }

    // ---- per-pixel tracing ----------------------------------------------------------------
    /// Per-pixel tracing: far cells are left at their exit plus their clearance (one query),
    /// stored bricks are walked cell by cell over their surface-cell masks (walk).
    Hit trace(const float o[3], const float d[3], float t_start, uint32_t& queries, TileCounters& tc) const {
        Hit hit;
        float inv[3], t0, t1;
        inverse_direction(d, inv);
        if (!clip(o, d, inv, t0, t1)) return hit;
        float t = std::max(t_start, t0);
        for (int step = 0; step < kMaxSteps && t <= t1; ++step) {
            float p[3];
            for (int a = 0; a < 3; ++a) p[a] = o[a] + t * d[a];
            int cell[3];
            cell_of(p, cell);
            const int bx = cell[0] >> 3, by = cell[1] >> 3, bz = cell[2] >> 3;
            const size_t ci = cell_index(bx, by, bz);
            if (const int b = brick_[ci]; b >= 0) {
                const int status = walk(o, d, inv, t, t1, b, queries, tc, hit);
                if (status != kResume) return hit;
                continue;
            }
            ++queries;
            const float c = clear_[ci];
            if (c < 0) {  // the ray is inside the solid
                hit.hit = true, hit.t = t;
                for (int a = 0; a < 3; ++a) hit.n[a] = -d[a];
                return hit;
            }
            // No stored brick here, so no rendered surface: leave the cell box, then the exit
            // point's own ball (every point of the closed box has clearance ≥ c).
            const float base[3] = {float(bx * 8), float(by * 8), float(bz * 8)};
            const float hi[3] = {base[0] + 8, base[1] + 8, base[2] + 8};
            float t_next = exit_t(o, d, inv, base, hi) + c;
            const float tcl = tile_clear_[tile_index(bx, by, bz)];
            if (tcl >= 0) {  // a far tile: its box may be left further on
                const float tlo[3] = {float((bx >> 3) * 64), float((by >> 3) * 64), float((bz >> 3) * 64)};
                const float thi[3] = {tlo[0] + 64, tlo[1] + 64, tlo[2] + 64};
                t_next = std::max(t_next, exit_t(o, d, inv, tlo, thi) + tcl);
            }
            t = std::max(t_next, t) + kNudge;
        }
        return hit;
    }

    /// Plain sphere tracing (the baseline of docs/TRACING.md "Modes"): every step is the sampled
    /// clearance C(p) of the point itself (the Sampler's region lookup, no region-exit jumps, no
    /// brick map); the same cell-by-cell traversal near the surface.
    Hit trace_sphere(const float o[3], const float d[3], uint32_t& queries) const {
        Hit hit;
        float inv[3], t0, t1;
        inverse_direction(d, inv);
        if (!clip(o, d, inv, t0, t1)) return hit;
        float t = t0;
        for (int step = 0; step < kMaxSteps && t <= t1; ++step) {
            float p[3];
            for (int a = 0; a < 3; ++a) p[a] = o[a] + t * d[a];
            const Region r = s_.locate(p);
            ++queries;
            if (r.kind != RegionKind::Brick) {
                const float v = r.value - offset_;
                if (!(v > 0)) {
                    hit.hit = true, hit.t = t;
                    for (int a = 0; a < 3; ++a) hit.n[a] = -d[a];
                    return hit;
                }
                float inner = kInf;
                for (int a = 0; a < 3; ++a) inner = std::min(inner, std::min(p[a] - r.lo[a], r.hi[a] - p[a]));
                t += std::max(std::max(inner, 0.0f) + std::max(v - e_max_, 0.0f), kNudge);
                continue;
            }
            const float base[3] = {r.lo[0], r.lo[1], r.lo[2]};
            const float clearance = brick_clearance_apriori(r.brick, base, p);
            if (clearance > std::max(kSwitch, footprint(t))) {
                t += clearance;
                continue;
            }
            const int status = cells(o, d, inv, t, t1, queries, hit);
            if (status != kResume) return hit;
        }
        return hit;
    }

    static constexpr int kHit = 0, kMiss = 1, kResume = 2;

    /// 3D DDA state of the ray at t: its cell, the steps and the crossing parameters.
    void dda_init(const float o[3], const float d[3], const float inv3[3], float t, int cell[3], int stepc[3],
                  float tmax[3], float tdelta[3]) const {
        const int N = g_.resolution;
        for (int a = 0; a < 3; ++a) {
            const float p = o[a] + t * d[a];
            cell[a] = clamped_cell(p, N - 1);
            const float inv = inv3[a];
            if (d[a] > 1e-12f) {
                stepc[a] = 1, tdelta[a] = inv, tmax[a] = (float(cell[a] + 1) - o[a]) * inv;
            } else if (d[a] < -1e-12f) {
                stepc[a] = -1, tdelta[a] = -inv, tmax[a] = (float(cell[a]) - o[a]) * inv;
            } else {
                stepc[a] = 0, tdelta[a] = kInf, tmax[a] = kInf;
            }
        }
    }

    /// The fast modes' walk (docs/TRACING.md "Surface-cell walk"): 3D DDA from t through stored
    /// bricks. A cell is read (one query) and solved exactly only where the brick's surface-cell
    /// mask has its bit; every other cell has all corners > 0, so no root, and is crossed with a
    /// bit test. Returns kHit (hit filled), kMiss (left the domain) or kResume (entered a brick
    /// cell without stored samples; t is just inside it).
    /// b_first: the stored brick holding the ray's point at t (the caller looked it up).
    int walk(const float o[3], const float d[3], const float inv[3], float& t, float t_end, int b_first, uint32_t& queries,
             TileCounters& tc, Hit& hit) const {
        const int N = g_.resolution;
        int cell[3], stepc[3];
        float tmax[3], tdelta[3];
        dda_init(o, d, inv, t, cell, stepc, tmax, tdelta);
        // Inside a brick the cell is its local index li = 64 lx + 8 ly + lz (the mask's bit), and
        // the cells left along each axis (this one included) are the bytes of `left`: the brick
        // is left when one of them runs out. An axis the ray does not move along keeps 0x7f.
        Crossings cross(tmax, tdelta);
        const int sx = stepc[0], sy = stepc[1], sz = stepc[2];
        const int dli[5] = {0, 64 * sx, 8 * sy, 0, sz};        // by Crossings::step()'s bit
        const uint32_t dleft[5] = {0, 1u, 1u << 8, 0, 1u << 16};
        int bx = cell[0] & ~7, by = cell[1] & ~7, bz = cell[2] & ~7;  // the brick's first cell
        auto cells_left = [](int l, int s) { return uint32_t(s > 0 ? 8 - l : s < 0 ? l + 1 : 0x7f); };
        uint32_t left = cells_left(cell[0] & 7, sx) | cells_left(cell[1] & 7, sy) << 8 |
                        cells_left(cell[2] & 7, sz) << 16 | 0x7fu << 24;
        int li = ((cell[0] & 7) << 6) | ((cell[1] & 7) << 3) | (cell[2] & 7);
        int b = b_first;
        float off, sc;
        const std::atomic<uint64_t>* mask = enter_brick(b, off, sc);
        const float t_call = t;
        float t_in = t;
        uint64_t steps = 0;
        int status = kResume;
        for (int iter = 0; iter < 3 * N + 3; ++iter) {
            const float t_out = std::min(cross.next(), t_end);
            ++steps;
            if ((mask[li >> 6].load(std::memory_order_relaxed) >> (li & 63)) & 1) {
                ++queries;
                float c[8];
                const int lx = li >> 6, ly = (li >> 3) & 7, lz = li & 7;
                const int here[3] = {bx + lx, by + ly, bz + lz};
                s_.corners_affine(b, lx, ly, lz, off, sc, c);
                if (solve_cell(o, d, here, c, t_in, t_out, hit)) {
                    status = kHit;
                    break;
                }
            }
            if (t_out >= t_end) {
                t = t_end;
                status = kMiss;
                break;
            }
            const int axis = cross.step();
            li += dli[axis];
            left -= dleft[axis];
            t_in = t_out;
            if ((left - 0x01010101u) & ~left & 0x80808080u) {  // a byte ran out: into the next brick
                if (!(left & 0xffu)) bx += 8 * sx, left |= 8u, li -= 512 * sx;  // li: back into [0, 512)
                if (!(left & 0xff00u)) by += 8 * sy, left |= 8u << 8, li -= 64 * sy;
                if (!(left & 0xff0000u)) bz += 8 * sz, left |= 8u << 16, li -= 8 * sz;
                if (unsigned(bx) >= unsigned(N) || unsigned(by) >= unsigned(N) || unsigned(bz) >= unsigned(N)) {
                    t = t_end;
                    status = kMiss;
                    break;
                }
                b = brick_[cell_index(bx >> 3, by >> 3, bz >> 3)];
                if (b < 0) {
                    t = std::max(t_in, t_call) + kNudge;
                    break;
                }
                mask = enter_brick(b, off, sc);
            }
        }
        if (status == kResume && b >= 0) t = std::max(t_in, t_call) + kNudge;  // out of iterations
        tc.cell_steps += steps;
        return status;
    }

    /// Entering stored brick b: its lines are fetched in parallel (the cells this ray reads next
    /// are in it), its surface-cell mask is filled if it is not yet and returned, and off / sc
    /// get its dequantization in voxels with the render offset subtracted.
    const std::atomic<uint64_t>* enter_brick(int b, float& off, float& sc) const {
        off = s_.brick_offset_voxels(b) - offset_, sc = s_.brick_scale_voxels(b);
        const char* q = static_cast<const char*>(g_.brick_data) + size_t(b) * brick_bytes_;
        if (brick_bytes_ == 729) {  // 8 bits: 12 or 13 lines, unrolled
#pragma GCC unroll 12
            for (int i = 0; i < 12; ++i) __builtin_prefetch(q + 64 * i);
            __builtin_prefetch(q + 728);
        } else {
            for (size_t i = 0; i < brick_bytes_; i += 64) __builtin_prefetch(q + i);
            __builtin_prefetch(q + brick_bytes_ - 1);
        }
        return surface_cells(b).word;
    }

    /// Plain sphere tracing's cell-by-cell traversal (3D DDA) from t: every cell is read (one
    /// query each; not the first, which the caller's query just read) and solved exactly when a
    /// corner is ≤ 0. Returns kHit (hit filled), kMiss (left the domain) or kResume (a cell well
    /// above the surface, or a brick without samples: back to sphere steps from t).
    int cells(const float o[3], const float d[3], const float inv[3], float& t, float t_end, uint32_t& queries,
              Hit& hit) const {
        const int N = g_.resolution;
        int cell[3], stepc[3];
        float tmax[3], tdelta[3];
        dda_init(o, d, inv, t, cell, stepc, tmax, tdelta);
        const float resume_above = kSwitch + 2 * e_max_ + 1;
        size_t brick_key = ~size_t(0);
        int b = -1;
        float off = 0, sc = 0;
        float t_in = t;
        for (int iter = 0; iter < 3 * N + 3; ++iter) {
            const float t_out = std::min(std::min(tmax[0], tmax[1]), std::min(tmax[2], t_end));
            const size_t key = cell_index(cell[0] >> 3, cell[1] >> 3, cell[2] >> 3);
            if (key != brick_key) {  // the brick is looked up once per brick, not per cell
                b = brick_[key];
                brick_key = key;
                if (b >= 0) off = s_.brick_offset_voxels(b) - offset_, sc = s_.brick_scale_voxels(b);
            }
            if (iter > 0) ++queries;
            if (b < 0) {
                t = t_in;
                return kResume;
            }
            float c[8];
            s_.corners_affine(b, cell[0] & 7, cell[1] & 7, cell[2] & 7, off, sc, c);
            const float cmin = std::min(std::min(std::min(c[0], c[1]), std::min(c[2], c[3])),
                                        std::min(std::min(c[4], c[5]), std::min(c[6], c[7])));
            if (cmin <= 0 && solve_cell(o, d, cell, c, t_in, t_out, hit)) return kHit;
            if (t_out >= t_end) {
                t = t_end;
                return kMiss;
            }
            if (cmin > resume_above) {
                t = t_out;
                return kResume;
            }
            const int axis = (tmax[0] < tmax[1]) ? (tmax[0] < tmax[2] ? 0 : 2) : (tmax[1] < tmax[2] ? 1 : 2);
            cell[axis] += stepc[axis];
            if (cell[axis] < 0 || cell[axis] >= N) {
                t = t_end;
                return kMiss;
            }
            tmax[axis] += tdelta[axis];
            t_in = t_out;
        }
        t = t_in;
        return kResume;
    }

    /// The ray's segment in a cell: its entry point x0 in cell coordinates, its length and
    /// (trilinear) the interpolant along it, the cubic k0 + k1 s + k2 s² + k3 s³.
    struct CellSegment {
        float x0[3], len;
        float k0 = 0, k1 = 0, k2 = 0, k3 = 0;
    };

    /// First root of the interpolant (corners c, offset applied) along the ray in
    /// [t_in, t_out] inside `cell`. Fills hit and returns true when there is one. Inline: the
    /// cubic and its Bernstein no-root test, which settles two of three surface cells the walk
    /// reads (its state stays in registers); the rest out of line (solve_segment).
    bool solve_cell(const float o[3], const float d[3], const int cell[3], const float c[8], float t_in,
                    float t_out, Hit& hit) const {
        CellSegment g;
        for (int a = 0; a < 3; ++a) g.x0[a] = o[a] + t_in * d[a] - float(cell[a]);
        g.len = std::max(t_out - t_in, 0.0f);
        if (opt_.interpolation == Interpolation::Trilinear) {
            // The trilinear interpolant along p(s) = x0 + s d as nested lerps, one axis at a time:
            // along x each edge is linear in s, along y each face quadratic, along z the cubic
            // (about half the operations of its expanded monomials).
            const float dx = d[0], dy = d[1], dz = d[2], x = g.x0[0], y = g.x0[1], z = g.x0[2];
            float ea[4], eb[4];  // x-edges (y, z) = (j >> 1, j & 1): ea + eb s
            for (int j = 0; j < 4; ++j) {
                const float delta = c[4 + j] - c[j];
                ea[j] = c[j] + delta * x, eb[j] = delta * dx;
            }
            float f[2][3];  // z = 0, 1 faces: f0 + f1 s + f2 s²
            for (int zz = 0; zz < 2; ++zz) {
                const float ga = ea[2 + zz] - ea[zz], gb = eb[2 + zz] - eb[zz];
                f[zz][0] = ea[zz] + y * ga;
                f[zz][1] = eb[zz] + y * gb + dy * ga;
                f[zz][2] = dy * gb;
            }
            const float w0 = f[1][0] - f[0][0], w1 = f[1][1] - f[0][1], w2 = f[1][2] - f[0][2];
            g.k0 = f[0][0] + z * w0;
            g.k1 = f[0][1] + z * w1 + dz * w0;
            g.k2 = f[0][2] + z * w2 + dz * w1;
            g.k3 = dz * w2;
            // Bernstein form on [0, len]: the cubic lies in the hull of its control values, so
            // all of them clearly positive means no root in this cell.
            const float len = g.len, k0 = g.k0;
            const float a1 = g.k1 * len, a2 = g.k2 * len * len, a3 = g.k3 * len * len * len;
            const float b1 = k0 + a1 * (1.0f / 3), b2 = k0 + (2 * a1 + a2) * (1.0f / 3), b3 = k0 + a1 + a2 + a3;
            const float tol = kBernsteinTol * (1 + std::fabs(k0) + std::fabs(a1) + std::fabs(a2) + std::fabs(a3));
            if (std::min(std::min(k0, b1), std::min(b2, b3)) > tol) return false;
        }
        return solve_segment(o, d, cell, c, g, t_in, hit);
    }

    /// solve_cell past the Bernstein test: the first sign change of the interpolant on the
    /// segment, bracketed exactly between breakpoints where it is monotonic (trilinear: the
    /// roots of the cubic's derivative) or linear (tetrahedral: the Kuhn planes x = y, y = z,
    /// x = z).
    __attribute__((noinline)) bool solve_segment(const float o[3], const float d[3], const int cell[3],
                                                 const float c[8], const CellSegment& g, float t_in,
                                                 Hit& hit) const {
        const float* x0 = g.x0;
        const float len = g.len, k0 = g.k0, k1 = g.k1, k2 = g.k2, k3 = g.k3;
        auto at = [&](float s, float f[3]) {
            for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        };
        float bp[5];
        int nb = 0;
        bp[nb++] = 0;
        if (opt_.interpolation == Interpolation::Trilinear) {
            // The derivative's Bernstein coefficients (u = s / len) of one sign: the cubic is
            // monotonic on the whole segment, so no breakpoints are needed.
            const float a1 = k1 * len, a2 = k2 * len * len, a3 = k3 * len * len * len;
            const float d0 = a1, d1 = a1 + a2, d2 = a1 + 2 * a2 + 3 * a3;
            if ((d0 >= 0 && d1 >= 0 && d2 >= 0) || (d0 <= 0 && d1 <= 0 && d2 <= 0)) {
                if (k0 <= 0) return finish(o, d, cell, c, x0, 0.0f, t_in, hit);
                const float f_len = ((k3 * len + k2) * len + k1) * len + k0;
                if (f_len > 0) return false;
                return finish(o, d, cell, c, x0, newton(k0, k1, k2, k3, 0.0f, len, k0, f_len), t_in, hit);
            }
            // f'(s) = 3 k3 s² + 2 k2 s + k1
            const float qa = 3 * k3, qb = 2 * k2, qc = k1;
            float r[2];
            int nr = 0;
            if (std::fabs(qa) > 1e-12f) {
                const float disc = qb * qb - 4 * qa * qc;
                if (disc >= 0) {
                    const float sq = std::sqrt(disc);
                    const float q = -0.5f * (qb + std::copysign(sq, qb));  // stable quadratic
                    r[nr++] = q / qa;
                    if (q != 0) r[nr++] = qc / q;
                }
            } else if (std::fabs(qb) > 1e-12f) {
                r[nr++] = -qc / qb;
            }
            if (nr == 2 && r[0] > r[1]) std::swap(r[0], r[1]);
            for (int i = 0; i < nr; ++i)
                if (r[i] > 0 && r[i] < len) bp[nb++] = r[i];
        } else {
            float r[3];
            int nr = 0;
            const int pairs[3][2] = {{0, 1}, {1, 2}, {0, 2}};
            for (auto& pr : pairs) {
                const float dd = d[pr[0]] - d[pr[1]];
                if (std::fabs(dd) > 1e-12f) {
                    const float s = (x0[pr[1]] - x0[pr[0]]) / dd;
                    if (s > 0 && s < len) r[nr++] = s;
                }
            }
            for (int i = 1; i < nr; ++i)  // at most 3: insertion sort
                for (int j = i; j > 0 && r[j - 1] > r[j]; --j) std::swap(r[j - 1], r[j]);
            for (int i = 0; i < nr; ++i) bp[nb++] = r[i];
        }
        bp[nb++] = len;
        auto eval = [&](float s) {
            if (opt_.interpolation == Interpolation::Trilinear) return ((k3 * s + k2) * s + k1) * s + k0;
            float f[3];
            at(s, f);
            return interp(c, f);
        };
        float sa = bp[0], fa = eval(sa);
        if (fa <= 0) return finish(o, d, cell, c, x0, 0.0f, t_in, hit);
        for (int i = 1; i < nb; ++i) {
            const float sb = bp[i], fb = eval(sb);
            if (fb <= 0) {
                float s;
                if (opt_.interpolation == Interpolation::Tetrahedral) {
                    s = sa + (sb - sa) * (fa / (fa - fb));  // linear on this piece: exact
                } else {
                    s = newton(k0, k1, k2, k3, sa, sb, fa, fb);
                }
                return finish(o, d, cell, c, x0, s, t_in, hit);
            }
            sa = sb, fa = fb;
        }
        return false;
    }

    /// The root of the cubic k0 + k1 s + k2 s² + k3 s³ (the trilinear interpolant along the ray)
    /// in [sa, sb], where it is monotonic and brackets one (fa > 0 ≥ fb): safeguarded Newton
    /// (Horner), regula falsi to start and bisection when a step leaves the bracket. Stops at
    /// |f| < kRootTol or a step below 1e-4 voxels: 1–2 steps for 98 % of the hits of the 512³
    /// bench frame, at most 5 (the step test alone took 4–15 steps at grazing hits).
    static float newton(float k0, float k1, float k2, float k3, float sa, float sb, float fa, float fb) {
        float lo = sa, hi = sb;
        float s = sa + (sb - sa) * (fa / (fa - fb));
        if (!(s > lo && s < hi)) s = 0.5f * (lo + hi);
        for (int it = 0; it < 24; ++it) {
            const float p = ((k3 * s + k2) * s + k1) * s + k0;
            if (p > 0) lo = s;
            else hi = s;
            // On the zero set to 1e-5 voxels (|∇f| ≈ 1): done. Where the ray grazes the surface
            // (f' ≈ 0 at the root, a near-double root) Newton converges only linearly and the
            // step test below would take 4–15 more steps to pin down an ill-conditioned t.
            if (std::fabs(p) < kRootTol) break;
            const float dp = (3 * k3 * s + 2 * k2) * s + k1;
            float sn = dp != 0 ? s - p / dp : 0.5f * (lo + hi);
            if (!(sn > lo && sn < hi)) sn = 0.5f * (lo + hi);
            const float step = std::fabs(sn - s);
            s = sn;
            if (step < 1e-4f || hi - lo < 1e-4f) break;
        }
        return std::min(std::max(s, lo), hi);
    }

    bool finish(const float[3], const float d[3], const int[3], const float c[8], const float x0[3], float s,
                float t_in, Hit& hit) const {
        float f[3];
        for (int a = 0; a < 3; ++a) f[a] = std::min(std::max(x0[a] + s * d[a], 0.0f), 1.0f);
        float g[3];
        if (opt_.interpolation == Interpolation::Trilinear)
            trilinear_gradient(c, f[0], f[1], f[2], g);
        else
            tetrahedral(c, f[0], f[1], f[2], g);
        hit.hit = true;
        hit.t = t_in + s;
        for (int a = 0; a < 3; ++a) hit.n[a] = g[a];
        return true;
    }

    // ---- shading ----------------------------------------------------------------------
    void trace_and_shade(int px, int py, float t_start, TileCounters& tc) const {
        float o[3], d[3];
        pixel_voxel_ray(px, py, o, d);
        uint32_t q = 0;
        const Hit hit = opt_.mode == TraceMode::Sphere ? trace_sphere(o, d, q) : trace(o, d, t_start, q, tc);
        Staging& img = *tc.out;
        const size_t i = img.at(px, py);
        img.queries[i] = q;
        tc.pixel(q, hit.hit);
        if (!hit.hit) {
            img.background(i, 1, kBackground);
            return;
        }
        float n[3] = {hit.n[0], hit.n[1], hit.n[2]};
        float len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        if (!(len > 0)) n[0] = -d[0], n[1] = -d[1], n[2] = -d[2], len = 1;
        const float inv_len = 1.0f / len;
        for (float& v : n) v *= inv_len;
        img.depth[i] = float(hit.t * h_);
        img.mask[i] = 1;
        for (int a = 0; a < 3; ++a) img.normal[3 * i + a] = n[a];
        const float lambert = std::fabs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
        float ao = 1;
        if (opt_.ambient_occlusion) {
            // A few field samples along the normal: occlusion where the field is below the
            // distance travelled (Quilez-style, weights halving).
            const float delta = std::max(1.5f, n_ / 96.0f);
            float occ = 0, w = 0.5f;
            float sign = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) > 0 ? -1.0f : 1.0f;  // face the eye
            for (int k = 1; k <= 4; ++k, w *= 0.5f) {
                const float dist = k * delta;
                float p[3];
                for (int a = 0; a < 3; ++a) p[a] = o[a] + hit.t * d[a] + sign * n[a] * dist;
                const float v = s_.value(p, opt_.interpolation) - offset_;
                ++tc.ao_queries;
                occ += w * std::min(std::max((dist - v) / dist, 0.0f), 1.0f);
            }
            ao = std::min(std::max(1.0f - 1.6f * occ, 0.0f), 1.0f);
        }
        const float shade = (0.12f + 0.88f * lambert) * ao;
        for (int a = 0; a < 3; ++a) img.rgb[3 * i + a] = kAlbedo[a] * shade;
    }

    // ---- recursive frustum tracing --------------------------------------------------------
    /// One frustum's march along its centre ray (docs/TRACING.md, "Recursive frustum tracing").
    struct March {
        int x0, y0, x1, y1;
        float oc[3], dc[3], a0, k;  // voxel_cone
        float t, tq;                // proven empty up to t; the next query point
        int steps;
        enum { kGoing, kStopped, kMissed } state;
    };

    void march_begin(March& m, int x0, int y0, int x1, int y1, float t, TileCounters& tc) const {
        ++tc.frustums;
        m.x0 = x0, m.y0 = y0, m.x1 = x1, m.y1 = y1;
        voxel_cone(x0, y0, x1, y1, m.oc, m.dc, m.a0, m.k);
        // No domain point (so no surface) projects on the centre ray before the nearest box
        // corner's projection: a linear function over the box is smallest at a vertex.
        float t_box = kInf;
        for (int i = 0; i < 8; ++i) {
            const float corner[3] = {(i & 4) ? n_ : 0.0f, (i & 2) ? n_ : 0.0f, (i & 1) ? n_ : 0.0f};
            t_box = std::min(t_box, (corner[0] - m.oc[0]) * m.dc[0] + (corner[1] - m.oc[1]) * m.dc[1] +
                                        (corner[2] - m.oc[2]) * m.dc[2]);
        }
        m.t = m.tq = std::max(t, t_box - kNudge);
        m.steps = 0;
        m.state = March::kGoing;
    }

    /// One query of the march. Over-relaxed stepping (Keinert et al. 2014, "Enhanced sphere
    /// tracing"): query ω steps ahead; where that ball does not reach back to the proven-empty t,
    /// fall back to t.
    void march_step(March& m, TileCounters& tc) const {
        if (m.steps++ >= kMaxSteps) {
            m.state = March::kStopped;
            return;
        }
        if (m.t > t_far_) {  // the whole frustum is past the domain: every pixel misses
            m.state = March::kMissed;
            return;
        }
        float p[3];
        for (int a = 0; a < 3; ++a) p[a] = m.oc[a] + m.tq * m.dc[a];
        const float R = ball(p);
        ++tc.frustum_queries;
        const float rho = m.a0 + m.k * m.tq;
        const bool near = R <= rho * (1 + opt_.split_margin) + kMinAdvance;
        if (m.tq > m.t && !(frustum_back_cover(R, m.a0, m.k, m.tq) >= m.tq - m.t)) {
            // The over-relaxed step went too far: the ball at tq does not reach back to t.
            if (near) m.state = March::kStopped;  // the surface is close ahead: split at t
            m.tq = m.t;
            return;
        }
        m.t = m.tq;  // empty up to tq (covered, or tq was t)
        if (near) {
            m.state = March::kStopped;
            return;
        }
        const float dt = frustum_step(R, m.a0, m.k, m.tq);
        m.tq = m.t + opt_.over_relaxation * dt;
        m.t += dt;
    }

    /// Recursive frustum tracing of pixels [x0, x1) × [y0, y1) from t (the tile: one frustum).
    void frustum(int x0, int y0, int x1, int y1, float t, TileCounters& tc) const {
        const int rect[4] = {x0, y0, x1, y1};
        march_all(&rect, 1, t, tc);
    }

    /// Frustums for rectangles {x0, y0, x1, y1} (single pixels are traced at once), all from t.
    /// Their marches are independent chains of queries (each query waits for the last one's
    /// result): stepping them in turn lets the core overlap them.
    void march_all(const int (*rects)[4], int n_rects, float t, TileCounters& tc) const {
        March m[4];
        int n = 0;
        for (int r = 0; r < n_rects; ++r) {
            const int x0 = rects[r][0], y0 = rects[r][1], x1 = rects[r][2], y1 = rects[r][3];
            if (x1 - x0 == 1 && y1 - y0 == 1) trace_and_shade(x0, y0, t, tc);
            else march_begin(m[n++], x0, y0, x1, y1, t, tc);
        }
        for (bool going = true; going;) {
            going = false;
            for (int i = 0; i < n; ++i)
                if (m[i].state == March::kGoing) {
                    march_step(m[i], tc);
                    going = true;
                }
        }
        for (int i = 0; i < n; ++i) finish_march(m[i], tc);
    }

    /// A stopped march: its pixels miss, go to the walk, or to 4 children.
    void finish_march(const March& m, TileCounters& tc) const {
        if (m.state == March::kMissed) {
            miss(m.x0, m.y0, m.x1, m.y1, tc);
            return;
        }
        // A small frustum (≤ 4×4 pixels) whose cross-section is already narrow (fine pixels) hands
        // its pixels to the walk here rather than to 2×2 frustums: they cross a few more cells
        // (bit tests), which costs less than the 2×2 level's queries near the surface.
        if (m.x1 - m.x0 <= 4 && m.y1 - m.y0 <= 4 && m.a0 + m.k * m.t < kWalkBelow) {
            for (int y = m.y0; y < m.y1; ++y)
                for (int x = m.x0; x < m.x1; ++x) trace_and_shade(x, y, m.t, tc);
            return;
        }
        split(m.x0, m.y0, m.x1, m.y1, m.t, tc);
    }

    /// The (up to 4) children of [x0, x1) × [y0, y1) (2 when one side is a single pixel),
    /// starting where the parent stopped: its frustum up to t is free.
    void split(int x0, int y0, int x1, int y1, float t, TileCounters& tc) const {
        const int xm = (x1 - x0) > 1 ? (x0 + x1) / 2 : x1, ym = (y1 - y0) > 1 ? (y0 + y1) / 2 : y1;
        int kids[4][4];
        int n = 0;
        auto add = [&](int a0, int b0, int a1, int b1) {
            if (a0 >= a1 || b0 >= b1) return;
            kids[n][0] = a0, kids[n][1] = b0, kids[n][2] = a1, kids[n][3] = b1;
            ++n;
        };
        add(x0, y0, xm, ym), add(xm, y0, x1, ym), add(x0, ym, xm, y1), add(xm, ym, x1, y1);
        march_all(kids, n, t, tc);
    }

    /// Pixels [x0, x1) × [y0, y1) miss (no queries): row by row.
    void miss(int x0, int y0, int x1, int y1, TileCounters& tc) const {
        const size_t w = size_t(x1 - x0);
        Staging& img = *tc.out;
        for (int y = y0; y < y1; ++y) {
            const size_t i = img.at(x0, y);
            std::memset(img.queries.data() + i, 0, w * sizeof(uint32_t));
            img.background(i, w, kBackground);
        }
        tc.histogram[0] += w * size_t(y1 - y0);
    }

    static constexpr float kBackground[3] = {0.12f, 0.12f, 0.14f};
    static constexpr float kAlbedo[3] = {0.85f, 0.80f, 0.72f};

    Sampler s_;
    const GridView& g_;
    const Camera& cam_;
    const RayGen rg_;
    const RenderOptions& opt_;
    float n_;
    double h_;
    float offset_, e_max_;
    float fwd_[3];
    float eye_v_[3];                 // eye, voxel units
    std::vector<float> ray_col_, ray_row_;  // init_ray_tables
    float footprint0_, footprint_slope_;
    float boundary_clearance_;
    float t_far_;
    int nb_ = 0;                     // brick cells per axis
    std::shared_ptr<const BrickMap> map_;
    const int32_t* brick_ = nullptr;      // map_'s arrays
    const float* clear_ = nullptr;
    const float* tile_clear_ = nullptr;
    std::shared_ptr<BrickTable> table_;  // per stored brick, filled on first use
    BrickMask* mask_ = nullptr;          // table_'s entries
    BrickInfo* info_ = nullptr;
    uint32_t stamp_ = 0;                 // table_'s stamp
    size_t brick_bytes_ = 0;             // one brick's samples
};

constexpr float Tracer::kBackground[3];
constexpr float Tracer::kAlbedo[3];

}  // namespace

namespace {
/// Copies n bytes to dst; streaming stores when both ends are 16-byte aligned and n is a
/// multiple of 16 (dst lines are not read first and not kept in the caches).
void copy_out(void* dst, const void* src, size_t n) {
#if defined(__SSE2__)
    if ((reinterpret_cast<uintptr_t>(dst) & 15) == 0 && (n & 15) == 0) {
        auto* d = static_cast<__m128i*>(dst);
        const auto* s = static_cast<const unsigned char*>(src);
        for (size_t i = 0; i < n / 16; ++i) _mm_stream_si128(d + i, _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + 16 * i)));
        return;
    }
#endif
    std::memcpy(dst, src, n);
}
void stream_fence() {
#if defined(__SSE2__)
    _mm_sfence();
#endif
}
void flush(const Staging& t, RenderImages& img) {
    const size_t w = size_t(t.w);
    for (int r = 0; r < t.h; ++r) {
        const size_t src = size_t(r) * w, dst = size_t(t.y0 + r) * img.width + t.x0;
        copy_out(img.depth.data() + dst, t.depth.data() + src, w * sizeof(float));
        copy_out(img.queries.data() + dst, t.queries.data() + src, w * sizeof(uint32_t));
        copy_out(img.rgb.data() + 3 * dst, t.rgb.data() + 3 * src, 3 * w * sizeof(float));
        copy_out(img.normal.data() + 3 * dst, t.normal.data() + 3 * src, 3 * w * sizeof(float));
        std::memcpy(img.mask.data() + dst, t.mask.data() + src, w);
    }
}
}  // namespace

std::string render_kernel(const GridView& grid, const Camera& cam, const RenderOptions& opt, RenderImages& img,
                          RenderStats& stats, TraceCache* cache) {
    if (std::string err = grid.validate(); !err.empty()) return "invalid grid: " + err;
    if (cam.width <= 0 || cam.height <= 0) return "image size must be positive";
    if (cam.orthographic ? !(cam.ortho_height > 0) : !(cam.fov_deg > 0 && cam.fov_deg < 180))
        return cam.orthographic ? "ortho_height must be positive" : "fov must be in (0, 180) degrees";
    if (opt.tile_size < 1) return "tile_size must be ≥ 1";
    if (!(opt.over_relaxation >= 1 && opt.over_relaxation <= 2)) return "over_relaxation must be in [1, 2]";
    const auto start = std::chrono::steady_clock::now();
    const size_t np = size_t(cam.width) * cam.height;
    img.width = cam.width, img.height = cam.height;
    // Allocated once, not zero-filled: every pixel is written exactly once (trace_and_shade or
    // miss), by the tile that owns it.
    img.rgb.allocate(3 * np);
    img.depth.allocate(np);
    img.normal.allocate(3 * np);
    img.mask.allocate(np);
    img.queries.allocate(np);

    const Tracer tracer(grid, cam, opt, cache);
    const int ts = opt.tile_size;
    const int ntx = (cam.width + ts - 1) / ts, nty = (cam.height + ts - 1) / ts;
    tbb::enumerable_thread_specific<TileCounters> counters;
    tbb::enumerable_thread_specific<Staging> staging;
    auto body = [&](const tbb::blocked_range<int>& range) {
        TileCounters& tc = counters.local();
        Staging& out = staging.local();
        tc.out = &out;
        for (int i = range.begin(); i != range.end(); ++i) {
            const int tx = i % ntx, ty = i / ntx;
            const int x0 = tx * ts, y0 = ty * ts, x1 = std::min(x0 + ts, cam.width), y1 = std::min(y0 + ts, cam.height);
            out.begin(x0, y0, x1, y1);
            tracer.render_tile(x0, y0, x1, y1, tc);
            flush(out, img);
        }
        stream_fence();  // this thread's streaming stores are visible before the render returns
    };
    if (opt.threads > 0) {
        tbb::task_arena arena(opt.threads);
        arena.execute([&] { tbb::parallel_for(tbb::blocked_range<int>(0, ntx * nty, 1), body); });
    } else {
        tbb::parallel_for(tbb::blocked_range<int>(0, ntx * nty, 1), body);
    }

    stats = RenderStats();
    for (const TileCounters& c : counters) {  // integer sums: independent of the thread count
        stats.frustum_queries += c.frustum_queries;
        stats.frustums += c.frustums;
        stats.ao_queries += c.ao_queries;
        stats.pixel_queries += c.pixel_queries;
        stats.hits += c.hits;
        stats.cell_steps += c.cell_steps;
        for (int b = 0; b < kQueryHistogramBins; ++b) stats.histogram[b] += c.histogram[b];
    }
    stats.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    return {};
}

