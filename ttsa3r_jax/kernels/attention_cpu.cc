// Softmax attention for XLA's CPU backend, as an XLA FFI custom call (float32).
//
//   out[g, i, h, :] = sum_j softmax_j(scale * q[g, i, h, :] . k[g, j, h, :]) v[g, j, h, :]
//
// q: (..., Nq, H, D), k and v: (..., Nk, H, D), out: like q; the leading dimensions are one flat batch. The same
// arithmetic as the explicit float32 attention (logits = (q . k) * scale, probabilities = exp(l - max) / sum,
// then the probabilities times the values); only the order of the sums inside the products differs, as between
// any two GEMM libraries. Work items are (batch, head) pairs on XLA's intra-op thread pool; per item the keys are
// packed transposed (D x Nk) and the values contiguous (Nk x D), then blocks of up to 6 queries go through a
// register-blocked logits product, the softmax and the values product while their logits sit in L1.
// Compiled on the user's machine by ttsa3r_jax/kernels/attention.py (g++ -O3 -march=native).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

typedef float vf __attribute__((vector_size(32)));
typedef float vfu __attribute__((vector_size(32), aligned(4)));  // unaligned loads and stores
typedef int32_t vi __attribute__((vector_size(32)));
constexpr int kLanes = 8;
constexpr int kRows = 6;   // queries per block
constexpr int kCols = 16;  // two vectors of key columns / value channels per microkernel

inline vf load(const float* p) { return *reinterpret_cast<const vfu*>(p); }
inline void store(float* p, vf x) { *reinterpret_cast<vfu*>(p) = x; }
inline vf splat(float s) { return vf{s, s, s, s, s, s, s, s}; }

// exp for x <= 0 (arguments are logits minus their row maximum): Cephes' single-precision polynomial after the
// reduction x = n ln 2 + r, |r| <= ln 2 / 2; below -87.3 the result is flushed to 0.
inline vf exp_nonpositive(vf x) {
  const vf lo = splat(-87.33654f);
  vi tiny = x < lo;
  x = x < lo ? lo : x;
  vf fx = x * splat(1.44269504088896341f) + splat(0.5f);
  vi t = __builtin_convertvector(fx, vi);
  vf tf = __builtin_convertvector(t, vf);
  vi above = tf > fx;  // truncation rounded up (fx < 0): floor is one less
  t = t + above;       // above is -1 where true
  tf = __builtin_convertvector(t, vf);
  vf r = x - tf * splat(0.693359375f) - tf * splat(-2.12194440e-4f);
  vf r2 = r * r;
  vf p = splat(1.9875691500e-4f);
  p = p * r + splat(1.3981999507e-3f);
  p = p * r + splat(8.3334519073e-3f);
  p = p * r + splat(4.1665795894e-2f);
  p = p * r + splat(1.6666665459e-1f);
  p = p * r + splat(5.0000001201e-1f);
  p = p * r2 + r + splat(1.0f);
  vi bits = (t + 127) << 23;
  vf scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  vf y = p * scale;
  return tiny ? splat(0.0f) : y;
}

inline float exp_nonpositive(float x) {
  vf v = exp_nonpositive(splat(x));
  return v[0];
}

// logits[r, j0 .. j0 + 16) = scale * q_r . kt[:, j0 .. j0 + 16) for R query rows (q packed R x D).
template <int R>
inline void logits_block(const float* q, const float* kt, int d_size, int nk_pad, int j0, float scale,
                         float* logits) {
  vf c0[R], c1[R];
  for (int r = 0; r < R; ++r) c0[r] = c1[r] = splat(0.0f);
  for (int d = 0; d < d_size; ++d) {
    vf b0 = load(kt + d * nk_pad + j0), b1 = load(kt + d * nk_pad + j0 + kLanes);
    for (int r = 0; r < R; ++r) {
      vf a = splat(q[r * d_size + d]);
      c0[r] += a * b0;
      c1[r] += a * b1;
    }
  }
  for (int r = 0; r < R; ++r) {
    store(logits + r * nk_pad + j0, c0[r] * splat(scale));
    store(logits + r * nk_pad + j0 + kLanes, c1[r] * splat(scale));
  }
}

// out[r, c0 .. c0 + W) = sum_j probs[r, j] v[j, c0 .. c0 + W) (W = 8 or 16 channels; v packed Nk x D).
template <int R, int NV>
inline void values_block(const float* probs, const float* v, int d_size, int nk, int nk_pad, int c0,
                         float* out, int64_t out_stride) {
  vf acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < NV; ++u) acc[r][u] = splat(0.0f);
  for (int j = 0; j < nk; ++j) {
    vf b[NV];
    for (int u = 0; u < NV; ++u) b[u] = load(v + j * d_size + c0 + u * kLanes);
    for (int r = 0; r < R; ++r) {
      vf a = splat(probs[r * nk_pad + j]);
      for (int u = 0; u < NV; ++u) acc[r][u] += a * b[u];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < NV; ++u) store(out + r * out_stride + c0 + u * kLanes, acc[r][u]);
}

// Row-wise softmax of R rows of nk logits (in place; the padding columns are not read).
inline void softmax_rows(float* logits, int rows, int nk, int nk_pad) {
  for (int r = 0; r < rows; ++r) {
    float* row = logits + r * nk_pad;
    int j = 0;
    vf vmax = splat(-INFINITY);
    for (; j + kLanes <= nk; j += kLanes) {
      vf x = load(row + j);
      vmax = x > vmax ? x : vmax;
    }
    float m = -INFINITY;
    for (int u = 0; u < kLanes; ++u) m = std::max(m, vmax[u]);
    for (; j < nk; ++j) m = std::max(m, row[j]);
    vf vsum = splat(0.0f);
    j = 0;
    for (; j + kLanes <= nk; j += kLanes) {
      vf e = exp_nonpositive(load(row + j) - splat(m));
      store(row + j, e);
      vsum += e;
    }
    float s = 0.0f;
    for (; j < nk; ++j) {
      row[j] = exp_nonpositive(row[j] - m);
      s += row[j];
    }
    for (int u = 0; u < kLanes; ++u) s += vsum[u];
    j = 0;
    for (; j + kLanes <= nk; j += kLanes) store(row + j, load(row + j) / splat(s));
    for (; j < nk; ++j) row[j] = row[j] / s;
  }
}

template <int R>
void query_block(const float* q, const float* kt, const float* v, int d_size, int nk, int nk_pad, float scale,
                 float* logits, float* out, int64_t out_stride) {
  for (int j0 = 0; j0 < nk_pad; j0 += kCols) logits_block<R>(q, kt, d_size, nk_pad, j0, scale, logits);
  softmax_rows(logits, R, nk, nk_pad);
  int c0 = 0;
  for (; c0 + kCols <= d_size; c0 += kCols)
    values_block<R, 2>(logits, v, d_size, nk, nk_pad, c0, out, out_stride);
  for (; c0 < d_size; c0 += kLanes) values_block<R, 1>(logits, v, d_size, nk, nk_pad, c0, out, out_stride);
}

using BlockFn = void (*)(const float*, const float*, const float*, int, int, int, float, float*, float*, int64_t);
constexpr BlockFn kBlocks[kRows + 1] = {nullptr,         query_block<1>, query_block<2>, query_block<3>,
                                        query_block<4>, query_block<5>, query_block<6>};

struct Problem {
  const float *q, *k, *v;
  float* out;
  int64_t groups, nq, nk, heads, d;
  float scale;
};

// One (batch, head) pair, with the caller's scratch.
void attend_one(const Problem& p, int64_t item, std::vector<float>& scratch) {
  const int64_t g = item / p.heads, h = item % p.heads;
  const int d = static_cast<int>(p.d), nk = static_cast<int>(p.nk);
  const int nk_pad = (nk + kCols - 1) / kCols * kCols;
  const int64_t row = p.heads * p.d;  // stride between tokens
  scratch.resize(static_cast<size_t>(d) * nk_pad + static_cast<size_t>(nk) * d + kRows * d +
                 static_cast<size_t>(kRows) * nk_pad);
  float* kt = scratch.data();
  float* vp = kt + static_cast<size_t>(d) * nk_pad;
  float* qb = vp + static_cast<size_t>(nk) * d;
  float* logits = qb + kRows * d;
  const float* kg = p.k + (g * p.nk) * row + h * p.d;
  const float* vg = p.v + (g * p.nk) * row + h * p.d;
  for (int j = 0; j < nk; ++j) {
    for (int c = 0; c < d; ++c) kt[c * nk_pad + j] = kg[j * row + c];
    std::memcpy(vp + static_cast<size_t>(j) * d, vg + j * row, sizeof(float) * d);
  }
  for (int c = 0; c < d; ++c)
    for (int j = nk; j < nk_pad; ++j) kt[c * nk_pad + j] = 0.0f;
  const float* qg = p.q + (g * p.nq) * row + h * p.d;
  float* og = p.out + (g * p.nq) * row + h * p.d;
  for (int64_t i0 = 0; i0 < p.nq; i0 += kRows) {
    const int rows = static_cast<int>(std::min<int64_t>(kRows, p.nq - i0));
    for (int r = 0; r < rows; ++r) std::memcpy(qb + r * d, qg + (i0 + r) * row, sizeof(float) * d);
    kBlocks[rows](qb, kt, vp, d, nk, nk_pad, p.scale, logits, og + i0 * row, row);
  }
}

// Shared between the caller and the pool tasks; tasks that start after the work is gone only touch this.
struct Work {
  Problem problem;
  int64_t items;
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
};

void drain(Work& w) {
  std::vector<float> scratch;
  for (int64_t item; (item = w.next.fetch_add(1)) < w.items;) {
    attend_one(w.problem, item, scratch);
    w.done.fetch_add(1, std::memory_order_release);
  }
}

ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                     ffi::Buffer<ffi::F32> v, float scale, ffi::ResultBuffer<ffi::F32> out) {
  auto qd = q.dimensions(), kd = k.dimensions(), vd = v.dimensions();
  const size_t rank = qd.size();
  if (rank < 3 || kd.size() != rank || vd.size() != rank)
    return ffi::Error::InvalidArgument("attention: q, k, v need the same rank >= 3");
  int64_t groups = 1, kgroups = 1;
  for (size_t i = 0; i + 3 < rank; ++i) {
    groups *= qd[i];
    kgroups *= kd[i];
    if (kd[i] != qd[i] || vd[i] != qd[i]) return ffi::Error::InvalidArgument("attention: batch dims differ");
  }
  const int64_t nq = qd[rank - 3], nk = kd[rank - 3], heads = qd[rank - 2], d = qd[rank - 1];
  if (kd[rank - 2] != heads || vd[rank - 2] != heads || kd[rank - 1] != d || vd[rank - 1] != d ||
      vd[rank - 3] != nk)
    return ffi::Error::InvalidArgument("attention: k and v must be (..., Nk, H, D) with q's H and D");
  if (d % kLanes != 0 || nk < 1) return ffi::Error::InvalidArgument("attention: D must be a multiple of 8");
  auto work = std::make_shared<Work>();
  work->problem = Problem{q.typed_data(), k.typed_data(), v.typed_data(), out->typed_data(), groups, nq, nk,
                          heads, d, scale};
  work->items = groups * heads;
  if (nq == 0 || work->items == 0) return ffi::Error::Success();
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->items) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([work] { drain(*work); });
  drain(*work);
  while (work->done.load(std::memory_order_acquire) < work->items) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(Ttsa3rAttentionF32, Attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale")
                                  .Ret<ffi::Buffer<ffi::F32>>());
