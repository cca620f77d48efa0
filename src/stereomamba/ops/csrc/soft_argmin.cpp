// Fused disparity regression for CPU tensors: linear interpolation of cost logits along the
// columns and the disparity axis, softmax over disparity and the expectation sum_k k p_k, per
// pixel, without materialising the (D, H, W) volume. Written for stereomamba.
//
// U: (b, d, R, w) logits already interpolated to the output rows. Optional column taps (length
// W) interpolate each row to W columns, Uc[j, x] = cw_lo[x] U[j, c_lo[x]] + cw_hi[x] U[j, c_hi[x]]
// (without them W = w and Uc = U). Level k of the output volume is
// V_k = w_lo[k] Uc[lo[k]] + w_hi[k] Uc[hi[k]]  (the 1-D linear taps of the trilinear upsampling,
// computed in Python). Forward: disp = sum_k k softmax_k(V), and the per-pixel max m and sum s of
// the softmax (two small (b, R, W) maps). Backward, from those: dV_k = exp(V_k - m) / s (k - disp) g,
// sent back to U through the same taps.
//
// Each task owns whole output rows. It first gathers the row's d coarse levels into one
// contiguous (d, W) buffer: read straight from U, the levels lie a whole (R, w) plane apart, and
// those power-of-two strides map every level to the same cache sets (reading in place, a
// 16 x 256 x 512 band took 23.8 ms forward; through the buffer 13.4 ms, 2 threads, 2026-12-16). The D levels are then recomputed per block of columns, never stored.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

constexpr int64_t kBlock = 64;  // columns per block: a (D, kBlock) level buffer stays in L1/L2
// The level loops ask for 16 lanes: with AVX-512 that is one zmm register and libmvec's 16-wide exp,
// 1.4x faster here than gcc's default 8 (2026-12-16). Asked per loop, so the other kernels keep
// the compiler's default width.

struct Taps {
  std::vector<int64_t> lo, hi;
};

Taps taps_of(const torch::Tensor& lo, const torch::Tensor& hi, int64_t n, const char* what) {
  TORCH_CHECK(lo.dim() == 1 && hi.sizes() == lo.sizes(), "soft_argmin_cpp: ", what, " lo/hi must be 1-D of equal length");
  auto lo64 = lo.to(torch::kLong).contiguous(), hi64 = hi.to(torch::kLong).contiguous();
  Taps t{std::vector<int64_t>(lo64.data_ptr<int64_t>(), lo64.data_ptr<int64_t>() + lo64.numel()),
         std::vector<int64_t>(hi64.data_ptr<int64_t>(), hi64.data_ptr<int64_t>() + hi64.numel())};
  for (size_t k = 0; k < t.lo.size(); ++k)
    TORCH_CHECK(t.lo[k] >= 0 && t.lo[k] < n && t.hi[k] >= 0 && t.hi[k] < n, "soft_argmin_cpp: ", what,
                " tap out of range");
  return t;
}

// Both interpolations; empty column taps mean none along the columns. The column taps are int32
// so that the row gathers vectorise (AVX-512 gathers take 32-bit indices).
template <typename T>
struct Interp {
  Taps levels;
  const T *wl, *wh, *cwl, *cwh;
  std::vector<int32_t> col_lo, col_hi;
  int64_t D() const { return static_cast<int64_t>(levels.lo.size()); }
};

// The column interpolation of one task's row and its adjoint, in one place. `coarse` is the task's
// row of U (or of gU), (d, w) with plane stride `plane`; `fine` is the contiguous (d, W) buffer.
// Forward: fine <- the interpolated rows (coarse is only read, hence the callers' const_cast).
// Adjoint: coarse += the transpose applied to fine.
template <typename T, bool kAdjoint>
void interpolate_columns(T* coarse, T* fine, int64_t d, int64_t w, int64_t plane, int64_t W, const Interp<T>& ip) {
  const int32_t *lo = ip.col_lo.data(), *hi = ip.col_hi.data();
  const T *p = ip.cwl, *q = ip.cwh;
  const bool none = ip.col_lo.empty();
  for (int64_t j = 0; j < d; ++j) {
    T* __restrict__ c = coarse + j * plane;
    T* __restrict__ f = fine + j * W;
    if (!kAdjoint && none) {
      std::copy(c, c + w, f);
    } else if (!kAdjoint) {
#pragma omp simd simdlen(16)
      for (int64_t x = 0; x < W; ++x) f[x] = p[x] * c[lo[x]] + q[x] * c[hi[x]];
    } else if (none) {
      for (int64_t x = 0; x < w; ++x) c[x] += f[x];
    } else {
      // lo and hi may coincide (clamped edge taps), and neighbouring x share taps: a plain
      // sequential accumulation (a vectorised scatter would lose colliding updates)
      for (int64_t x = 0; x < W; ++x) c[lo[x]] += p[x] * f[x];
      for (int64_t x = 0; x < W; ++x) c[hi[x]] += q[x] * f[x];
    }
  }
}

// v (D, n) <- the levels of columns [x0, x0 + n) of rows (d, W); m (n) <- their max over k.
template <typename T>
void levels_of_block(const T* rows, int64_t W, int64_t x0, int64_t n, const Interp<T>& ip, T* v, T* m) {
  const int64_t D = ip.D();
  for (int64_t x = 0; x < n; ++x) m[x] = -std::numeric_limits<T>::infinity();
  for (int64_t k = 0; k < D; ++k) {
    const T *a = rows + ip.levels.lo[k] * W + x0, *b = rows + ip.levels.hi[k] * W + x0;
    const T p = ip.wl[k], q = ip.wh[k];
    T* vk = v + k * n;
#pragma omp simd simdlen(16)
    for (int64_t x = 0; x < n; ++x) {
      vk[x] = p * a[x] + q * b[x];
      m[x] = std::max(m[x], vk[x]);
    }
  }
}

template <typename T>
void forward_impl(const torch::Tensor& U, const Interp<T>& ip, int64_t W, torch::Tensor& out, torch::Tensor& max,
                  torch::Tensor& sum) {
  const int64_t b = U.size(0), d = U.size(1), R = U.size(2), w = U.size(3), D = ip.D();
  const T* pu = U.data_ptr<T>();
  T *po = out.data_ptr<T>(), *pm = max.data_ptr<T>(), *ps = sum.data_ptr<T>();
  at::parallel_for(0, b * R, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> rows(d * W), v(D * kBlock), t(kBlock);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t bb = task / R, r = task % R;
      interpolate_columns<T, false>(const_cast<T*>(pu) + (bb * d * R + r) * w, rows.data(), d, w, R * w, W, ip);
      for (int64_t x0 = 0; x0 < W; x0 += kBlock) {
        const int64_t n = std::min(kBlock, W - x0);
        T *o = po + task * W + x0, *m = pm + task * W + x0, *s = ps + task * W + x0;
        levels_of_block<T>(rows.data(), W, x0, n, ip, v.data(), m);
        for (int64_t x = 0; x < n; ++x) s[x] = t[x] = T(0);
        for (int64_t k = 0; k < D; ++k) {
          const T* vk = v.data() + k * n;
          const T level = T(k);
#pragma omp simd simdlen(16)
          for (int64_t x = 0; x < n; ++x) {
            const T e = std::exp(vk[x] - m[x]);
            s[x] += e;
            t[x] += level * e;
          }
        }
        for (int64_t x = 0; x < n; ++x) o[x] = t[x] / s[x];
      }
    }
  });
}

template <typename T>
void backward_impl(const torch::Tensor& U, const Interp<T>& ip, int64_t W, const torch::Tensor& out,
                   const torch::Tensor& max, const torch::Tensor& sum, const torch::Tensor& g, torch::Tensor& gU) {
  const int64_t b = U.size(0), d = U.size(1), R = U.size(2), w = U.size(3), D = ip.D();
  const T* pu = U.data_ptr<T>();
  const T *pg = g.data_ptr<T>(), *po = out.data_ptr<T>(), *pm = max.data_ptr<T>(), *ps = sum.data_ptr<T>();
  T* pgu = gU.data_ptr<T>();
  at::parallel_for(0, b * R, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> rows(d * W), g_rows(d * W), scale(kBlock), dv(kBlock);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t bb = task / R, r = task % R, offset = (bb * d * R + r) * w;
      interpolate_columns<T, false>(const_cast<T*>(pu) + offset, rows.data(), d, w, R * w, W, ip);
      std::fill(g_rows.begin(), g_rows.end(), T(0));
      for (int64_t x0 = 0; x0 < W; x0 += kBlock) {
        const int64_t n = std::min(kBlock, W - x0);
        const T *gr = pg + task * W + x0, *disp = po + task * W + x0, *m = pm + task * W + x0,
                *s = ps + task * W + x0;
        for (int64_t x = 0; x < n; ++x) scale[x] = gr[x] / s[x];  // p_k g = e_k g / s
        for (int64_t k = 0; k < D; ++k) {
          const int64_t lo = ip.levels.lo[k] * W + x0, hi = ip.levels.hi[k] * W + x0;
          const T *a = rows.data() + lo, *c = rows.data() + hi;
          T *ga = g_rows.data() + lo, *gc = g_rows.data() + hi;
          const T p = ip.wl[k], q = ip.wh[k], level = T(k);
#pragma omp simd simdlen(16)
          for (int64_t x = 0; x < n; ++x) dv[x] = std::exp(p * a[x] + q * c[x] - m[x]) * scale[x] * (level - disp[x]);
          // lo and hi may coincide (clamped edge taps): two separate accumulations, never aliased
#pragma omp simd simdlen(16)
          for (int64_t x = 0; x < n; ++x) ga[x] += p * dv[x];
#pragma omp simd simdlen(16)
          for (int64_t x = 0; x < n; ++x) gc[x] += q * dv[x];
        }
      }
      interpolate_columns<T, true>(pgu + offset, g_rows.data(), d, w, R * w, W, ip);
    }
  });
}

void check_weights(const torch::Tensor& U, const torch::Tensor& wl, const torch::Tensor& wh, size_t n,
                   const char* what) {
  TORCH_CHECK(wl.dim() == 1 && wh.sizes() == wl.sizes() && wl.scalar_type() == U.scalar_type() &&
                  wh.scalar_type() == U.scalar_type() && wl.is_contiguous() && wh.is_contiguous(),
              "soft_argmin_cpp: ", what, " weights must be contiguous 1-D tensors of U's dtype");
  TORCH_CHECK(static_cast<size_t>(wl.numel()) == n, "soft_argmin_cpp: ", what, " taps and weights differ in length");
}

// Checks U, the taps and the weights (one place for both entry points). Empty column taps: none.
template <typename T>
Interp<T> validated(const torch::Tensor& U, const torch::Tensor& lo, const torch::Tensor& hi, const torch::Tensor& wl,
                    const torch::Tensor& wh, const torch::Tensor& clo, const torch::Tensor& chi,
                    const torch::Tensor& cwl, const torch::Tensor& cwh) {
  TORCH_CHECK(U.size(3) <= std::numeric_limits<int32_t>::max(), "soft_argmin_cpp: too many columns");
  const Taps cols = taps_of(clo, chi, U.size(3), "column");
  Interp<T> ip{taps_of(lo, hi, U.size(1), "level"), nullptr, nullptr, nullptr, nullptr,
               std::vector<int32_t>(cols.lo.begin(), cols.lo.end()), std::vector<int32_t>(cols.hi.begin(), cols.hi.end())};
  check_weights(U, wl, wh, ip.levels.lo.size(), "level");
  check_weights(U, cwl, cwh, ip.col_lo.size(), "column");
  ip.wl = wl.data_ptr<T>();
  ip.wh = wh.data_ptr<T>();
  ip.cwl = cwl.data_ptr<T>();
  ip.cwh = cwh.data_ptr<T>();
  return ip;
}

void check_U(const torch::Tensor& U) {
  TORCH_CHECK(U.dim() == 4 && U.is_contiguous(), "soft_argmin_cpp: U must be a contiguous (b, d, R, W) tensor");
}

int64_t output_width(const torch::Tensor& U, const torch::Tensor& clo) {
  return clo.numel() ? clo.numel() : U.size(3);
}

void check_row_map(const torch::Tensor& map, const torch::Tensor& U, int64_t W, const char* what) {
  TORCH_CHECK(map.is_contiguous() && map.dim() == 3 && map.size(0) == U.size(0) && map.size(1) == U.size(2) &&
                  map.size(2) == W && map.scalar_type() == U.scalar_type(),
              "soft_argmin_cpp: ", what, " must be a contiguous (b, R, W) tensor of U's dtype");
}

// Returns {disparity, softmax max, softmax sum}; the last two are what the backward needs.
std::vector<torch::Tensor> soft_argmin_forward(torch::Tensor U, torch::Tensor lo, torch::Tensor hi, torch::Tensor wl,
                                               torch::Tensor wh, torch::Tensor clo, torch::Tensor chi,
                                               torch::Tensor cwl, torch::Tensor cwh) {
  check_U(U);
  const int64_t W = output_width(U, clo);
  auto out = torch::empty({U.size(0), U.size(2), W}, U.options());
  auto max = torch::empty_like(out), sum = torch::empty_like(out);
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "soft_argmin_cpp_forward", [&] {
    const auto ip = validated<scalar_t>(U, lo, hi, wl, wh, clo, chi, cwl, cwh);
    forward_impl<scalar_t>(U, ip, W, out, max, sum);
  });
  return {out, max, sum};
}

torch::Tensor soft_argmin_backward(torch::Tensor U, torch::Tensor lo, torch::Tensor hi, torch::Tensor wl,
                                   torch::Tensor wh, torch::Tensor clo, torch::Tensor chi, torch::Tensor cwl,
                                   torch::Tensor cwh, torch::Tensor out, torch::Tensor max, torch::Tensor sum,
                                   torch::Tensor g) {
  check_U(U);
  const int64_t W = output_width(U, clo);
  check_row_map(out, U, W, "disparity");
  check_row_map(max, U, W, "softmax max");
  check_row_map(sum, U, W, "softmax sum");
  check_row_map(g, U, W, "gradient");
  auto gU = torch::zeros_like(U);
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "soft_argmin_cpp_backward", [&] {
    const auto ip = validated<scalar_t>(U, lo, hi, wl, wh, clo, chi, cwl, cwh);
    backward_impl<scalar_t>(U, ip, W, out, max, sum, g, gU);
  });
  return gU;
}

}  // namespace

void register_soft_argmin(pybind11::module& m) {
  m.def("soft_argmin_forward", &soft_argmin_forward,
        "interpolate along columns and disparity + softmax + expectation (CPU)");
  m.def("soft_argmin_backward", &soft_argmin_backward, "its backward (CPU)");
}
