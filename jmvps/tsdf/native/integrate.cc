// jmvps.tsdf: the per-voxel and per-ray work of jmvps/tsdf, as XLA FFI custom calls (CPU).
//
// Three handlers, each with the same float arithmetic as the XLA code it replaces (which stays
// the reference and the path on other platforms):
//   JmvpsTsdfIntegrate - the voxel update of one frame's active blocks (`_sample`,
//     `_update_channels` of _integrate.py): the nearest pixel of every voxel's projection, its
//     features, the truncated signed distance and its weight, and the Curless & Levoy running
//     average of the voxel's channels, in place;
//   JmvpsTsdfActivate - the blocks the frame's truncation segments touch (`_activate`);
//   JmvpsTsdfCast - the march and the crossing refinement of `render` (_render.py), per ray.
// Integrate and Cast share their work between the caller thread and tasks of XLA's intra-op
// pool (`parallel_for`; a block or a ray is written by one thread).
//
// Integrate's layouts (row-major): pool (C, F, V) float32 with V = B^3 voxels at local index
// (lx * B + ly) * B + lz; surface (C,) bool; slots (A,) int32 (C = no slot); corners (A, 3)
// float32 camera-frame lower block corners; offsets (V, 3) camera-frame voxel-centre offsets in
// a block; table (H * W, P) float32 pixel features (interleaved); cam (5,) fx, fy, skew, cx, cy;
// scal (2,) mu, frame weight; count (1,) int32 active blocks.
//
// Built on first use by jmvps/tsdf/_native.py against jaxlib's FFI headers.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Params {
  const float* corners;
  const int32_t* slots;
  const float* offsets;
  const float* table;
  float* pool;
  bool* surface;
  int64_t capacity, voxels, channels, width, height;
  float fx, fy, skew, cx, cy, mu, frame_weight;
  int32_t has_weight, depth_slope, num_attributes, track_min_distance, features;
  float full_ratio, behind_weight, front_weight, max_weight;
  bool behind_band, front_band;
};

// Scratch of one block's voxels (per thread).
struct Scratch {
  std::vector<float> x, y, z, d, w, val, sdf;
  std::vector<int32_t> pix;
  void resize(int64_t V) {
    for (auto* a : {&x, &y, &z, &d, &w, &val, &sdf}) a->resize(V);
    pix.resize(V);
  }
};

// The Curless & Levoy average of one block's voxels (a separate function: inlined into
// update_block, GCC 12 does not vectorise it).
__attribute__((noinline)) void update_tsdf(float* __restrict T, float* __restrict Wt, const float* __restrict sd,
                                           const float* __restrict dd, float* __restrict ww, float* __restrict val,
                                           int64_t V, float mu, float behind, float bw, float fw, float max_weight) {
  for (int64_t v = 0; v < V; ++v) {
    const float sdf = sd[v];
    float w = dd[v] > 0.0f ? ww[v] : 0.0f;  // a sample needs a pixel with depth ...
    w = sdf > -mu ? w : 0.0f;               // ... and the voxel in front of -mu
    w = sdf > behind ? w : bw * w;          // the behind band's reduced weight
    w = sdf > 0.0f ? fw * w : w;            // the front weight
    const float vl = std::min(sdf / mu, 1.0f);
    const float w_old = Wt[v], t_old = T[v];
    const float w_sum = w_old + w;
    T[v] = w > 0.0f ? (w_old * t_old + w * vl) / (w > 0.0f ? w_sum : 1.0f) : t_old;
    Wt[v] = std::min(w_sum, max_weight);
    ww[v] = w;  // the sample's weight and value, for the attributes and min_distance
    val[v] = vl;
  }
}

// One block: (1) every voxel's camera-frame position and nearest pixel (-1: none), (2) the
// pixel's depth / weight / tangent plane, (3) the sample and the running average. Passes 1 and
// 3 are branch-free so that the compiler vectorises them; the update is written with selects
// and stores every voxel (unchanged ones get their old values back).
void update_block(const Params& p, int64_t i, Scratch& sc) {
  const int32_t s = p.slots[i];
  if (s < 0 || s >= p.capacity) return;  // padding, or a block the full pool refused
  const float bx = p.corners[3 * i], by = p.corners[3 * i + 1], bz = p.corners[3 * i + 2];
  const int64_t V = p.voxels;
  float* __restrict row = p.pool + static_cast<int64_t>(s) * p.channels * V;
  float* __restrict T = row;
  float* __restrict Wt = row + V;
  const float* __restrict off = p.offsets;
  float* __restrict x = sc.x.data();
  float* __restrict y = sc.y.data();
  float* __restrict z = sc.z.data();
  float* __restrict dd = sc.d.data();
  float* __restrict ww = sc.w.data();
  float* __restrict val = sc.val.data();
  float* __restrict sd = sc.sdf.data();
  int32_t* __restrict pix = sc.pix.data();
  const float mu = p.mu;
  const float W1 = static_cast<float>(p.width - 1), H1 = static_cast<float>(p.height - 1);
  const float fx = p.fx, fy = p.fy, skew = p.skew, cx = p.cx, cy = p.cy;
  const int32_t width = static_cast<int32_t>(p.width);
  for (int64_t v = 0; v < V; ++v) {
    const float xv = bx + off[3 * v], yv = by + off[3 * v + 1], zv = bz + off[3 * v + 2];
    const bool front = zv > 1e-6f;
    const float inv_z = 1.0f / (front ? zv : 1.0f);
    const float yn = yv * inv_z;
    const float u = std::floor(fx * xv * inv_z + skew * yn + cx + 0.5f);
    const float r = std::floor(fy * yn + cy + 0.5f);
    const bool inb = front & (u >= 0.0f) & (u <= W1) & (r >= 0.0f) & (r <= H1);
    x[v] = xv, y[v] = yv, z[v] = zv;
    const int32_t q = static_cast<int32_t>(r) * width + static_cast<int32_t>(u);
    pix[v] = inb ? q : -1;
  }
  // the pixel features, interleaved: pixel q's feature k at tb[q * P + k] (one cache line)
  const float* __restrict tb = p.table;
  const int64_t P = p.features;
  if (p.depth_slope) {
    const int32_t k = 1 + p.has_weight;
    for (int64_t v = 0; v < V; ++v) {
      const bool ok = pix[v] >= 0;
      const float* f = tb + (ok ? pix[v] : 0) * P;
      dd[v] = ok ? f[0] : 0.0f;
      // the signed distance to the nearest pixel's tangent plane
      sd[v] = ok ? f[0] - (f[k] * x[v] + f[k + 1] * y[v] + f[k + 2] * z[v]) : 0.0f;
    }
  } else {
    for (int64_t v = 0; v < V; ++v) {
      const bool ok = pix[v] >= 0;
      const float e = tb[(ok ? pix[v] : 0) * P];
      dd[v] = ok ? e : 0.0f;
      sd[v] = dd[v] - z[v];
    }
  }
  if (p.has_weight) {
    for (int64_t v = 0; v < V; ++v) {
      const float e = tb[(pix[v] >= 0 ? pix[v] : 0) * P + 1];
      ww[v] = pix[v] >= 0 ? e : 0.0f;
    }
  } else {
    for (int64_t v = 0; v < V; ++v) ww[v] = p.frame_weight;
  }
  const float behind = p.behind_band ? -mu * p.full_ratio : -3.0e38f;
  const float bw = p.behind_weight, fw = p.front_band ? p.front_weight : 1.0f;
  const float max_weight = p.max_weight;
  update_tsdf(T, Wt, sd, dd, ww, val, V, mu, behind, bw, fw, max_weight);
  int32_t below = 0;  // some voxel with T < 1 (JAX: min(T) < 1)
  for (int64_t v = 0; v < V; ++v) below |= T[v] < 1.0f ? 1 : 0;
  if (p.num_attributes) {
    float* __restrict A = row + 2 * V;
    const int32_t first = 1 + p.has_weight + 3 * p.depth_slope;
    for (int64_t v = 0; v < V; ++v) {
      const float wa = sd[v] < mu ? ww[v] : 0.0f;  // inside the band
      dd[v] = wa > 0.0f ? wa / (A[v] + wa) : 0.0f;     // the attribute's update fraction
      A[v] = std::min(A[v] + wa, max_weight);
    }
    for (int32_t a = 0; a < p.num_attributes; ++a) {
      float* __restrict o = row + (3 + a) * V;
      for (int64_t v = 0; v < V; ++v) {
        const float frac = dd[v];
        const float e = tb[(pix[v] >= 0 ? pix[v] : 0) * P + first + a];
        const float target = pix[v] >= 0 ? e : 0.0f;
        o[v] = frac > 0.0f ? o[v] + frac * (target - o[v]) : o[v];
      }
    }
  }
  if (p.track_min_distance) {
    float* __restrict m = row + (p.channels - 1) * V;
    for (int64_t v = 0; v < V; ++v) m[v] = ww[v] > 0.0f ? std::min(m[v], std::fabs(val[v])) : m[v];
  }
  p.surface[s] = below != 0;
}

// Runs body(i) for i in [0, n) in groups of `group`, on the caller thread and on up to
// pool.num_threads() tasks of XLA's intra-op pool pulling groups from an atomic counter; returns
// when every group is done. `make_body()` gives each participating thread its own body (with its
// own scratch). Both must hold copies, not references to the caller's frame: a task the pool
// starts late may still reach make_body() after the caller returned (it then finds no group).
template <typename MakeBody>
void parallel_for(ffi::ThreadPool& pool, int64_t n, int64_t group, MakeBody make_body) {
  struct Shared {
    std::atomic<int64_t> next{0}, done{0};
    std::mutex m;
    std::condition_variable cv;
  };
  auto sh = std::make_shared<Shared>();
  auto run = [sh, n, group, make_body]() {
    if (sh->next.load() * group >= n) return;  // started after all the work was taken
    auto body = make_body();
    for (;;) {
      const int64_t lo = sh->next.fetch_add(1) * group;
      if (lo >= n) return;
      const int64_t hi = std::min(n, lo + group);
      for (int64_t i = lo; i < hi; ++i) body(i);
      if (sh->done.fetch_add(hi - lo) + (hi - lo) == n) {
        std::lock_guard<std::mutex> lock(sh->m);
        sh->cv.notify_all();
      }
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), (n + group - 1) / group - 1);
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule(decltype(run)(run));  // (a copy per task)
  run();
  std::unique_lock<std::mutex> lock(sh->m);
  sh->cv.wait(lock, [&] { return sh->done.load() == n; });
}

ffi::Error Integrate(ffi::ThreadPool pool_threads, ffi::Buffer<ffi::F32> pool_in, ffi::Buffer<ffi::PRED> surface_in,
                     ffi::Buffer<ffi::S32> slots, ffi::Buffer<ffi::F32> corners, ffi::Buffer<ffi::F32> offsets,
                     ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> cam, ffi::Buffer<ffi::F32> scal,
                     ffi::Buffer<ffi::S32> count_buf, int32_t height, int32_t width, int32_t has_weight,
                     int32_t depth_slope, int32_t num_attributes, int32_t track_min_distance, float full_ratio,
                     float behind_weight, float front_weight, float max_weight,
                     ffi::ResultBuffer<ffi::F32> pool_out, ffi::ResultBuffer<ffi::PRED> surface_out) {
  auto pd = pool_in.dimensions();
  if (pd.size() != 3) return ffi::Error::InvalidArgument("pool must be (C, F, V)");
  const int64_t C = pd[0], F = pd[1], V = pd[2];
  const int64_t A = slots.element_count();
  if (table.dimensions().size() != 2) return ffi::Error::InvalidArgument("table must be (H * W, P)");
  const int64_t P = table.dimensions()[1];
  if (P > 32) return ffi::Error::InvalidArgument("at most 32 pixel features");
  if (pool_out->typed_data() != pool_in.typed_data() || surface_out->typed_data() != surface_in.typed_data())
    return ffi::Error::Internal("the pool must be updated in place (input_output_aliases)");
  Params p;
  p.corners = corners.typed_data();
  p.slots = slots.typed_data();
  p.offsets = offsets.typed_data();
  p.table = table.typed_data();
  p.pool = pool_out->typed_data();
  p.surface = surface_out->typed_data();
  p.capacity = C;
  p.voxels = V;
  p.channels = F;
  p.width = width;
  p.height = height;
  const float* c = cam.typed_data();
  p.fx = c[0], p.fy = c[1], p.skew = c[2], p.cx = c[3], p.cy = c[4];
  p.mu = scal.typed_data()[0];
  p.frame_weight = scal.typed_data()[1];
  p.has_weight = has_weight;
  p.depth_slope = depth_slope;
  p.num_attributes = num_attributes;
  p.track_min_distance = track_min_distance;
  p.features = static_cast<int32_t>(P);
  p.full_ratio = full_ratio;
  p.behind_weight = behind_weight;
  p.front_weight = front_weight;
  p.max_weight = max_weight;
  p.behind_band = full_ratio < 1.0f;
  p.front_band = front_weight < 1.0f;
  const int64_t n = std::min<int64_t>(std::max<int32_t>(count_buf.typed_data()[0], 0), A);
  if (n == 0) return ffi::Error::Success();

  parallel_for(pool_threads, n, 16, [p] {
    Scratch sc;
    sc.resize(p.voxels);
    return [p, sc](int64_t i) mutable { update_block(p, i, sc); };
  });
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------- block activation
// The blocks crossed by every pixel's truncation segment, as `_band_candidates` /
// `_touched_blocks` / `_compact` compute them in jmvps/tsdf/_integrate.py (same float
// arithmetic): the blocks of the segment's two ends and of the points just past each of its
// block-boundary crossings, at most `max_crossings` per axis. Output: the touched block ids in
// increasing order (the first `A`, padded with -1), their number, and whether some segment
// crosses more block boundaries along an axis than followed.

inline int32_t block_id(const float b[3], int32_t G) {  // -1 outside the grid
  bool inside = true;
  for (int k = 0; k < 3; ++k) inside = inside && (b[k] >= 0.0f) && (b[k] <= static_cast<float>(G - 1));
  if (!inside) return -1;
  int32_t bi[3];
  for (int k = 0; k < 3; ++k) bi[k] = static_cast<int32_t>(std::min(std::max(b[k], 0.0f), static_cast<float>(G - 1)));
  return (bi[0] * G + bi[1]) * G + bi[2];
}

ffi::Error Activate(ffi::Buffer<ffi::F32> depth, ffi::Buffer<ffi::F32> rays, ffi::Buffer<ffi::F32> scal,
                    int32_t grid, int32_t max_crossings, ffi::ResultBuffer<ffi::S32> ids_out,
                    ffi::ResultBuffer<ffi::S32> count_out, ffi::ResultBuffer<ffi::PRED> coarse_out) {
  // depth (h, w) of the touching pixels (0 = none); rays (3, h, w) world direction per unit depth;
  // scal: t (3), origin (3), block size in metres, mu
  const int64_t n = depth.element_count();
  if (static_cast<int64_t>(rays.element_count()) != 3 * n) return ffi::Error::InvalidArgument("rays must be (3, h, w) like depth");
  const float* d = depth.typed_data();
  const float* ray = rays.typed_data();
  const float* c = scal.typed_data();
  const float t[3] = {c[0], c[1], c[2]}, origin[3] = {c[3], c[4], c[5]};
  const float block_m = c[6], mu = c[7];
  const int32_t G = grid, J = max_crossings;
  const int64_t total = static_cast<int64_t>(G) * G * G;
  std::vector<uint8_t> touched(total, 0);
  bool coarse = false;
  for (int64_t i = 0; i < n; ++i) {
    const float di = d[i];
    const bool has = di > 0.0f;
    if (!has) continue;
    const float z0 = std::max(di - mu, 0.0f), z1 = di + mu;
    float q0[3], q1[3], b0[3], b1[3], dq[3], gap[3];
    for (int k = 0; k < 3; ++k) {
      const float r = ray[k * n + i];
      q0[k] = (t[k] + z0 * r - origin[k]) / block_m;
      q1[k] = (t[k] + z1 * r - origin[k]) / block_m;
      b0[k] = std::floor(q0[k]);
      b1[k] = std::floor(q1[k]);
      dq[k] = q1[k] - q0[k];
      gap[k] = std::fabs(b1[k] - b0[k]);
      coarse = coarse || gap[k] > static_cast<float>(J);
    }
    int32_t id = block_id(b0, G);
    if (id >= 0) touched[id] = 1;
    id = block_id(b1, G);
    if (id >= 0) touched[id] = 1;
    for (int32_t j = 1; j <= J; ++j) {
      for (int k = 0; k < 3; ++k) {
        if (!(gap[k] >= static_cast<float>(j))) continue;
        const float plane = std::min(b0[k], b1[k]) + static_cast<float>(j);
        float sk = (plane - q0[k]) / dq[k];
        sk = std::min(std::max(sk + 1e-4f, 0.0f), 1.0f);
        float b[3];
        for (int m = 0; m < 3; ++m)
          b[m] = m == k ? (dq[k] > 0.0f ? plane : plane - 1.0f) : std::floor(q0[m] + sk * dq[m]);
        id = block_id(b, G);
        if (id >= 0) touched[id] = 1;
      }
    }
  }
  const int64_t A = ids_out->element_count();
  int32_t* ids = ids_out->typed_data();
  int64_t count = 0;
  for (int64_t b = 0; b < total; ++b) {
    if (touched[b]) {
      if (count < A) ids[count] = static_cast<int32_t>(b);
      ++count;
    }
  }
  for (int64_t k = count; k < A; ++k) ids[k] = -1;
  count_out->typed_data()[0] = static_cast<int32_t>(std::min<int64_t>(count, INT32_MAX));
  coarse_out->typed_data()[0] = coarse;
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------- ray casting
// The march and the crossing refinement of jmvps/tsdf/_render.py (`step`, `refine`, `_trilinear`)
// per ray, with the same float arithmetic in the same order: the XLA version batches the rays
// into phases of growing length, but each ray's steps depend on that ray alone.

struct Volume {
  const float* flat;          // voxels (C, F, V)
  const int32_t* block_index;  // (G^3,) pool slot or -1
  const int32_t* code;        // (G^3,) slot of a surface block, -1 other block of an occupied super-cell, -2
  int32_t B, G, R, F, V, S;
  float origin[3], vs, mu;
};

// Trilinear TSDF at p (with its gradient when grad != nullptr, all 8 voxels observed in *valid).
inline float trilinear(const Volume& vol, const float p[3], float* grad, bool* valid) {
  float fw[3][2];
  bool in[3][2];
  int32_t bb[3][2], ll[3][2];
  for (int a = 0; a < 3; ++a) {
    const float q = (p[a] - vol.origin[a]) / vol.vs - 0.5f;
    const float base = std::floor(q);
    const float f = q - base;
    fw[a][0] = 1.0f - f;
    fw[a][1] = f;
    const int32_t g = static_cast<int32_t>(base);
    for (int c = 0; c < 2; ++c) {
      const int32_t gg = g + c;
      in[a][c] = (gg >= 0) && (gg < vol.R);
      const int32_t gc = std::min(std::max(gg, 0), vol.R - 1);
      bb[a][c] = gc / vol.B;
      ll[a][c] = gc - bb[a][c] * vol.B;
    }
  }
  float terms[8], gr[3][8];
  bool ok_all = true;
  const int64_t FV = static_cast<int64_t>(vol.F) * vol.V;
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j)
      for (int k = 0; k < 2; ++k) {
        const int t = i * 4 + j * 2 + k;
        const int32_t slot = vol.block_index[(bb[0][i] * vol.G + bb[1][j]) * vol.G + bb[2][k]];
        const bool ok = in[0][i] && in[1][j] && in[2][k] && slot >= 0;
        const int64_t at = static_cast<int64_t>(ok ? slot : 0) * FV + (ll[0][i] * vol.B + ll[1][j]) * vol.B + ll[2][k];
        const float val = vol.flat[at];
        terms[t] = fw[0][i] * fw[1][j] * fw[2][k] * val;
        if (valid) ok_all = ok_all && ok && (vol.flat[at + vol.V] > 0.0f);
        if (grad) {
          const float t0 = fw[1][j] * fw[2][k] * val, t1 = fw[0][i] * fw[2][k] * val, t2 = fw[0][i] * fw[1][j] * val;
          gr[0][t] = i ? t0 : -t0;
          gr[1][t] = j ? t1 : -t1;
          gr[2][t] = k ? t2 : -t2;
        }
      }
  auto sum8 = [](const float* x) { return ((x[0] + x[4]) + (x[2] + x[6])) + ((x[1] + x[5]) + (x[3] + x[7])); };
  if (grad)
    for (int a = 0; a < 3; ++a) grad[a] = sum8(gr[a]) / vol.vs;
  if (valid) *valid = ok_all;
  return sum8(terms);
}

struct Ray {
  float dq[3], d[3], nrm, zs, ze;
};

// March: returns hit; z_hi (the first sample behind the surface) and z_lo (the one before it).
inline bool march(const Volume& vol, const float q0[3], const Ray& r, int32_t max_steps, float* z_lo, float* z_hi) {
  const int32_t B = vol.B, G = vol.G;
  const float S = static_cast<float>(vol.S);
  const float vs = vol.vs, mu = vol.mu;
  const int64_t FV = static_cast<int64_t>(vol.F) * vol.V;
  float z = r.zs, z_prev = r.zs, v_prev = 0.0f;
  bool ok_prev = false, hit = false;
  for (int32_t step = 0; step < max_steps; ++step) {
    float q[3], b[3];
    bool inside = true;
    for (int a = 0; a < 3; ++a) {
      q[a] = q0[a] + z * r.dq[a];
      b[a] = std::floor(q[a]);
      inside = inside && (b[a] >= 0.0f) && (b[a] < static_cast<float>(G));
    }
    int32_t bi[3], l[3];
    for (int a = 0; a < 3; ++a) {
      bi[a] = static_cast<int32_t>(std::min(std::max(b[a], 0.0f), static_cast<float>(G - 1)));
      l[a] = static_cast<int32_t>(std::min(std::max(std::floor((q[a] - b[a]) * static_cast<float>(B)), 0.0f),
                                           static_cast<float>(B - 1)));
    }
    const int32_t cb = inside ? vol.code[(bi[0] * G + bi[1]) * G + bi[2]] : -2;
    const bool alloc = cb >= 0;
    const float v = vol.flat[static_cast<int64_t>(std::max(cb, 0)) * FV + (l[0] * B + l[1]) * B + l[2]];
    const bool crossing = alloc && ok_prev && (v_prev > 0.0f) && (v < 0.0f);
    const float size = cb == -1 ? 1.0f : S;
    float jump = 0.0f;
    for (int a = 0; a < 3; ++a) {
      const float cell = std::floor(q[a] / size) * size;
      const bool moving = std::fabs(r.dq[a]) > 1e-12f;
      float t_exit = (r.dq[a] > 0.0f ? cell + size - q[a] : cell - q[a]) / (moving ? r.dq[a] : 1e-12f);
      t_exit = moving ? t_exit : INFINITY;
      jump = a == 0 ? t_exit : std::min(jump, t_exit);
    }
    jump = jump + 0.05f * vs / r.nrm;
    float trace = std::min(std::max(std::fabs(v) * mu, 0.5f * vs), (v > 0.99f ? 0.8f : 0.5f) * mu) / r.nrm;
    const bool secant = ok_prev && alloc && (v > 0.0f) && (v < v_prev) && (v_prev < 0.99f);
    const float aim = (z - z_prev) * v / (secant ? v_prev - v : 1.0f) + 0.5f * vs / r.nrm;
    if (secant) trace = std::min(std::max(aim, 0.5f * vs / r.nrm), 0.8f * mu / r.nrm);
    const bool move = !crossing;
    const float z_new = move ? z + (alloc ? trace : jump) : z;
    if (move) {
      z_prev = z;
      v_prev = v;
      ok_prev = alloc;
    }
    z = z_new;
    hit = hit || crossing;
    if (crossing || z_new > r.ze) break;
  }
  *z_lo = z_prev;
  *z_hi = z;
  return hit;
}

inline float secant_z(float zl, float vl, float zh, float vh) {
  const float z = zl + (zh - zl) * vl / (vl - vh > 1e-12f ? vl - vh : 1.0f);
  return std::min(std::max(z, zl), zh);
}

// Refinement of a hit: the crossing depth and the central-difference gradient (unnormalised).
inline bool refine(const Volume& vol, const float o[3], const Ray& r, float z_lo, float z_hi, int32_t steps, float* z_out,
                   float g[3]) {
  const float vs = vol.vs;
  auto at = [&](float z, int axis, float offset, float p[3]) {
    for (int a = 0; a < 3; ++a) p[a] = o[a] + z * r.d[a] + (a == axis ? offset : 0.0f);
  };
  z_lo = std::max(z_lo, r.zs);
  const float widen = 2.0f * vs / r.nrm;
  const float z_lo2 = z_lo - widen, z_hi2 = z_hi + widen;
  float p[3];
  bool ok_lo, ok_hi, ok2, ok3;
  at(z_lo, -1, 0.0f, p);
  float v_lo = trilinear(vol, p, nullptr, &ok_lo);
  at(z_hi, -1, 0.0f, p);
  float v_hi = trilinear(vol, p, nullptr, &ok_hi);
  at(z_lo2, -1, 0.0f, p);
  const float v2 = trilinear(vol, p, nullptr, &ok2);
  at(z_hi2, -1, 0.0f, p);
  const float v3 = trilinear(vol, p, nullptr, &ok3);
  const bool grow_lo = !(ok_lo && v_lo > 0.0f);
  const bool grow_hi = !(ok_hi && v_hi < 0.0f);
  if (grow_lo) z_lo = z_lo2, v_lo = v2, ok_lo = ok2;
  if (grow_hi) z_hi = z_hi2, v_hi = v3, ok_hi = ok3;
  const bool h = ok_lo && ok_hi && (v_lo > 0.0f) && (v_hi < 0.0f);
  float z = secant_z(z_lo, v_lo, z_hi, v_hi);
  for (int32_t it = 0; it < steps; ++it) {
    float grad[3];
    at(z, -1, 0.0f, p);
    const float val = trilinear(vol, p, grad, nullptr);
    const bool pos = val > 0.0f;
    if (pos) z_lo = z, v_lo = val;
    else z_hi = z, v_hi = val;
    const float slope = (grad[0] * r.d[0] + grad[2] * r.d[2]) + grad[1] * r.d[1];
    const float newton = z - val / (slope < 0.0f ? slope : -1.0f);
    const bool inside = (slope < 0.0f) && (newton > z_lo) && (newton < z_hi);
    z = inside ? newton : secant_z(z_lo, v_lo, z_hi, v_hi);
  }
  float vals[6];
  for (int a = 0; a < 3; ++a)
    for (int sgn = 0; sgn < 2; ++sgn) {
      at(z, a, sgn == 0 ? vs : -vs, p);
      vals[2 * a + sgn] = trilinear(vol, p, nullptr, nullptr);
    }
  for (int a = 0; a < 3; ++a) g[a] = vals[2 * a] - vals[2 * a + 1];
  *z_out = z;
  return h;
}

struct CastParams {
  Volume vol;
  float q0[3], o[3];
  const float *dq, *d, *nrm, *zs, *ze;
  const bool* alive;
  bool* hit;
  float *z, *g;
  int64_t n;
  int32_t max_steps, refine_steps;
};

void cast_ray(const CastParams& c, int64_t i) {
  const int64_t n = c.n;
  c.hit[i] = false, c.z[i] = 0.0f, c.g[i] = c.g[n + i] = c.g[2 * n + i] = 0.0f;
  if (!c.alive[i]) return;
  Ray r;
  for (int a = 0; a < 3; ++a) r.dq[a] = c.dq[a * n + i], r.d[a] = c.d[a * n + i];
  r.nrm = c.nrm[i], r.zs = c.zs[i], r.ze = c.ze[i];
  float z_lo, z_hi;
  if (!march(c.vol, c.q0, r, c.max_steps, &z_lo, &z_hi)) return;
  float zz, gg[3];
  c.hit[i] = refine(c.vol, c.o, r, z_lo, z_hi, c.refine_steps, &zz, gg);
  c.z[i] = zz;
  for (int a = 0; a < 3; ++a) c.g[a * n + i] = gg[a];
}

ffi::Error Cast(ffi::ThreadPool pool_threads, ffi::Buffer<ffi::F32> voxels, ffi::Buffer<ffi::S32> block_index,
                ffi::Buffer<ffi::S32> code, ffi::Buffer<ffi::F32> dq, ffi::Buffer<ffi::F32> d, ffi::Buffer<ffi::F32> nrm,
                ffi::Buffer<ffi::F32> zs, ffi::Buffer<ffi::F32> ze, ffi::Buffer<ffi::PRED> alive,
                ffi::Buffer<ffi::F32> scal, int32_t block_size, int32_t grid, int32_t resolution, int32_t super_cell,
                int32_t max_steps, int32_t refine_steps, ffi::ResultBuffer<ffi::PRED> hit_out,
                ffi::ResultBuffer<ffi::F32> z_out, ffi::ResultBuffer<ffi::F32> g_out) {
  // scal: q0 (3, the camera centre in block units), o (3, camera centre), origin (3), voxel size, mu
  auto vd = voxels.dimensions();
  if (vd.size() != 3) return ffi::Error::InvalidArgument("voxels must be (C, F, V)");
  CastParams w;
  Volume& vol = w.vol;
  vol.flat = voxels.typed_data();
  vol.block_index = block_index.typed_data();
  vol.code = code.typed_data();
  vol.B = block_size, vol.G = grid, vol.R = resolution, vol.S = super_cell;
  vol.F = static_cast<int32_t>(vd[1]), vol.V = static_cast<int32_t>(vd[2]);
  const float* c = scal.typed_data();
  for (int a = 0; a < 3; ++a) w.q0[a] = c[a], w.o[a] = c[3 + a], vol.origin[a] = c[6 + a];
  vol.vs = c[9], vol.mu = c[10];
  w.n = nrm.element_count();
  w.dq = dq.typed_data(), w.d = d.typed_data(), w.nrm = nrm.typed_data(), w.zs = zs.typed_data();
  w.ze = ze.typed_data(), w.alive = alive.typed_data();
  w.hit = hit_out->typed_data(), w.z = z_out->typed_data(), w.g = g_out->typed_data();
  w.max_steps = max_steps, w.refine_steps = refine_steps;
  if (w.n > 0) parallel_for(pool_threads, w.n, 256, [w] { return [w](int64_t i) { cast_ray(w, i); }; });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JmvpsTsdfIntegrate, Integrate,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int32_t>("height")
                                  .Attr<int32_t>("width")
                                  .Attr<int32_t>("has_weight")
                                  .Attr<int32_t>("depth_slope")
                                  .Attr<int32_t>("num_attributes")
                                  .Attr<int32_t>("track_min_distance")
                                  .Attr<float>("full_ratio")
                                  .Attr<float>("behind_weight")
                                  .Attr<float>("front_weight")
                                  .Attr<float>("max_weight")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JmvpsTsdfCast, Cast,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int32_t>("block_size")
                                  .Attr<int32_t>("grid")
                                  .Attr<int32_t>("resolution")
                                  .Attr<int32_t>("super_cell")
                                  .Attr<int32_t>("max_steps")
                                  .Attr<int32_t>("refine_steps")
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JmvpsTsdfActivate, Activate,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int32_t>("grid")
                                  .Attr<int32_t>("max_crossings")
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());
