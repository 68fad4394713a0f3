// jmvps.tsdf: the voxel update of one frame's active blocks, as an XLA FFI custom call (CPU).
//
// The same arithmetic as jmvps/tsdf/_integrate.py (`_sample`, `_update_channels`): for every
// voxel of every active block, the nearest pixel of its projection, that pixel's features, the
// truncated signed distance and its weight, and the Curless & Levoy running average of the
// voxel's channels, in place. Block activation and pool allocation stay in JAX; this replaces
// only the loop over chunks of blocks, which XLA:CPU runs as several loop fusions per chunk.
// The blocks are shared by the caller thread and one task per extra thread of XLA's intra-op
// pool, pulling groups of blocks from an atomic counter (a block is written by one thread).
//
// Layouts (row-major): pool (C, F, V) float32 with V = B^3 voxels at local index
// (lx * B + ly) * B + lz; surface (C,) bool; slots (A,) int32 (C = no slot); corners (A, 3)
// float32 camera-frame lower block corners; offsets (V, 3) camera-frame voxel-centre offsets in
// a block; table (H * W, P) float32 pixel features (interleaved); cam (5,) fx, fy, skew, cx, cy; scal (2,)
// mu, frame weight; count (1,) int32 active blocks.
//
// Built on first use by jmvps/tsdf/_native.py against jaxlib's FFI headers.

#include <algorithm>
#include <chrono>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <climits>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

std::atomic<int64_t> g_nanos{0};  // total time spent in the kernel (diagnostics)

struct Params {
  const float* corners;
  const int32_t* slots;
  const float* offsets;
  const float* table;
  float* pool;
  bool* surface;
  int64_t capacity, voxels, channels, pixels, width, height;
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

struct Work {
  Params p;
  int64_t count, group;
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
  std::mutex m;
  std::condition_variable cv;

  void run() {
    Scratch sc;
    sc.resize(p.voxels);
    for (;;) {
      const int64_t g = next.fetch_add(1);
      const int64_t lo = g * group;
      if (lo >= count) return;
      const int64_t hi = std::min(count, lo + group);
      for (int64_t i = lo; i < hi; ++i) update_block(p, i, sc);
      if (done.fetch_add(hi - lo) + (hi - lo) == count) {
        std::lock_guard<std::mutex> lock(m);
        cv.notify_all();
      }
    }
  }
};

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
  p.pixels = static_cast<int64_t>(width) * height;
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

  const auto t0 = std::chrono::steady_clock::now();
  auto work = std::make_shared<Work>();
  work->p = p;
  work->count = n;
  work->group = 16;
  const int64_t helpers = std::min<int64_t>(pool_threads.num_threads(), (n + work->group - 1) / work->group - 1);
  for (int64_t t = 0; t < helpers; ++t) pool_threads.Schedule([work] { work->run(); });
  work->run();
  std::unique_lock<std::mutex> lock(work->m);
  work->cv.wait(lock, [&] { return work->done.load() == n; });
  g_nanos += std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - t0).count();
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------- block activation
// The blocks crossed by every pixel's truncation segment, as `_band_candidates` /
// `_touched_blocks` / `_compact` compute them in jmvps/tsdf/_integrate.py (same float
// arithmetic): the blocks of the segment's two ends and of the points just past each of its
// block-boundary crossings, at most `max_crossings` per axis. Output: the touched block ids in
// increasing order (the first `A`, padded with -1), their number, and whether some segment
// crosses more block boundaries along an axis than followed.

inline int32_t block_id(const float b[3], bool ok, int32_t G) {
  bool inside = ok;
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
  if (rays.element_count() != 3 * n) return ffi::Error::InvalidArgument("rays must be (3, h, w) like depth");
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
    int32_t id = block_id(b0, true, G);
    if (id >= 0) touched[id] = 1;
    id = block_id(b1, true, G);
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
        id = block_id(b, true, G);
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

}  // namespace

// Nanoseconds spent in the kernel since the library was loaded (a diagnostic for benchmarks).
extern "C" int64_t JmvpsTsdfKernelNanos() { return g_nanos.load(); }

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
