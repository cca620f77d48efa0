// Fused disparity regression for CPU tensors: linear interpolation of cost logits along the
// disparity axis, softmax over disparity and the expectation sum_k k p_k, per pixel, without
// materialising the (D, H, W) volume. Written for stereomamba.
//
// U: (b, d, R, W) logits already interpolated to the output rows and columns. Level k of the
// output volume is  V_k = w_lo[k] * U[lo[k]] + w_hi[k] * U[hi[k]]  (the 1-D linear taps of the
// trilinear upsampling, computed in Python). Forward: disp = sum_k k softmax_k(V), and the
// per-pixel max m and sum s of the softmax (two small (b, R, W) maps). Backward, from those:
// dV_k = exp(V_k - m) / s (k - disp) g, scattered to U through the same taps. Each task owns whole
// output rows, vectorised over the row's pixels; the volume row (D x W) is recomputed, never stored.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <limits>
#include <vector>

namespace {

struct Taps {
  std::vector<int64_t> lo, hi;
};

Taps taps_of(const torch::Tensor& lo, const torch::Tensor& hi, int64_t d) {
  TORCH_CHECK(lo.dim() == 1 && hi.sizes() == lo.sizes(), "soft_argmin_cpp: lo/hi must be 1-D of equal length");
  auto lo64 = lo.to(torch::kLong).contiguous(), hi64 = hi.to(torch::kLong).contiguous();
  Taps t{std::vector<int64_t>(lo64.data_ptr<int64_t>(), lo64.data_ptr<int64_t>() + lo64.numel()),
         std::vector<int64_t>(hi64.data_ptr<int64_t>(), hi64.data_ptr<int64_t>() + hi64.numel())};
  for (size_t k = 0; k < t.lo.size(); ++k)
    TORCH_CHECK(t.lo[k] >= 0 && t.lo[k] < d && t.hi[k] >= 0 && t.hi[k] < d, "soft_argmin_cpp: tap out of range");
  return t;
}

// Per-pixel max of V over k and then the softmax sums s = sum e_k, t = sum k e_k, e_k = exp(V_k - m).
template <typename T>
void row_statistics(const T* U, int64_t plane, int64_t W, const Taps& taps, const T* wl, const T* wh, T* m, T* s,
                    T* t) {
  const int64_t D = static_cast<int64_t>(taps.lo.size());
  for (int64_t x = 0; x < W; ++x) m[x] = -std::numeric_limits<T>::infinity();
  for (int64_t k = 0; k < D; ++k) {
    const T *a = U + taps.lo[k] * plane, *b = U + taps.hi[k] * plane;
    const T p = wl[k], q = wh[k];
#pragma omp simd
    for (int64_t x = 0; x < W; ++x) m[x] = std::max(m[x], p * a[x] + q * b[x]);
  }
  for (int64_t x = 0; x < W; ++x) s[x] = t[x] = T(0);
  for (int64_t k = 0; k < D; ++k) {
    const T *a = U + taps.lo[k] * plane, *b = U + taps.hi[k] * plane;
    const T p = wl[k], q = wh[k], level = T(k);
#pragma omp simd
    for (int64_t x = 0; x < W; ++x) {
      const T e = std::exp(p * a[x] + q * b[x] - m[x]);
      s[x] += e;
      t[x] += level * e;
    }
  }
}

template <typename T>
void forward_impl(const torch::Tensor& U, const Taps& taps, const T* wl, const T* wh, torch::Tensor& out,
                  torch::Tensor& max, torch::Tensor& sum) {
  const int64_t b = U.size(0), d = U.size(1), R = U.size(2), W = U.size(3);
  const T* pu = U.data_ptr<T>();
  T *po = out.data_ptr<T>(), *pm = max.data_ptr<T>(), *ps = sum.data_ptr<T>();
  at::parallel_for(0, b * R, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> t(W);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t bb = task / R, r = task % R;
      T *o = po + task * W, *m = pm + task * W, *s = ps + task * W;
      row_statistics<T>(pu + (bb * d * R + r) * W, R * W, W, taps, wl, wh, m, s, t.data());
      for (int64_t x = 0; x < W; ++x) o[x] = t[x] / s[x];
    }
  });
}

template <typename T>
void backward_impl(const torch::Tensor& U, const Taps& taps, const T* wl, const T* wh, const torch::Tensor& out,
                   const torch::Tensor& max, const torch::Tensor& sum, const torch::Tensor& g, torch::Tensor& gU) {
  const int64_t b = U.size(0), d = U.size(1), R = U.size(2), W = U.size(3);
  const int64_t D = static_cast<int64_t>(taps.lo.size());
  const T* pu = U.data_ptr<T>();
  const T *pg = g.data_ptr<T>(), *po = out.data_ptr<T>(), *pm = max.data_ptr<T>(), *ps = sum.data_ptr<T>();
  T* pgu = gU.data_ptr<T>();
  at::parallel_for(0, b * R, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> scale(W), dv(W);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t bb = task / R, r = task % R;
      const T* u = pu + (bb * d * R + r) * W;
      T* gu = pgu + (bb * d * R + r) * W;
      const T *gr = pg + task * W, *disp = po + task * W, *m = pm + task * W, *s = ps + task * W;
      for (int64_t x = 0; x < W; ++x) scale[x] = gr[x] / s[x];  // p_k g = e_k g / s
      for (int64_t k = 0; k < D; ++k) {
        const int64_t lo = taps.lo[k] * R * W, hi = taps.hi[k] * R * W;
        const T *a = u + lo, *c = u + hi;
        T *ga = gu + lo, *gc = gu + hi;
        const T p = wl[k], q = wh[k], level = T(k);
#pragma omp simd
        for (int64_t x = 0; x < W; ++x) dv[x] = std::exp(p * a[x] + q * c[x] - m[x]) * scale[x] * (level - disp[x]);
        // lo and hi may coincide (clamped edge taps): two separate accumulations, never aliased
#pragma omp simd
        for (int64_t x = 0; x < W; ++x) ga[x] += p * dv[x];
#pragma omp simd
        for (int64_t x = 0; x < W; ++x) gc[x] += q * dv[x];
      }
    }
  });
}

// Checks U and the weights and returns the taps (one place for both entry points).
Taps validated_taps(const torch::Tensor& U, const torch::Tensor& lo, const torch::Tensor& hi,
                    const torch::Tensor& wl, const torch::Tensor& wh) {
  TORCH_CHECK(U.dim() == 4 && U.is_contiguous(), "soft_argmin_cpp: U must be a contiguous (b, d, R, W) tensor");
  TORCH_CHECK(wl.dim() == 1 && wh.sizes() == wl.sizes() && wl.scalar_type() == U.scalar_type() &&
                  wh.scalar_type() == U.scalar_type() && wl.is_contiguous() && wh.is_contiguous(),
              "soft_argmin_cpp: weights must be contiguous 1-D tensors of U's dtype");
  Taps taps = taps_of(lo, hi, U.size(1));
  TORCH_CHECK(static_cast<int64_t>(taps.lo.size()) == wl.numel(), "soft_argmin_cpp: taps and weights differ in length");
  return taps;
}

void check_row_map(const torch::Tensor& map, const torch::Tensor& U, const char* what) {
  TORCH_CHECK(map.is_contiguous() && map.dim() == 3 && map.size(0) == U.size(0) && map.size(1) == U.size(2) &&
                  map.size(2) == U.size(3) && map.scalar_type() == U.scalar_type(),
              "soft_argmin_cpp: ", what, " must be a contiguous (b, R, W) tensor of U's dtype");
}

// Returns {disparity, softmax max, softmax sum}; the last two are what the backward needs.
std::vector<torch::Tensor> soft_argmin_forward(torch::Tensor U, torch::Tensor lo, torch::Tensor hi, torch::Tensor wl,
                                               torch::Tensor wh) {
  const Taps taps = validated_taps(U, lo, hi, wl, wh);
  auto out = torch::empty({U.size(0), U.size(2), U.size(3)}, U.options());
  auto max = torch::empty_like(out), sum = torch::empty_like(out);
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "soft_argmin_cpp_forward", [&] {
    forward_impl<scalar_t>(U, taps, wl.data_ptr<scalar_t>(), wh.data_ptr<scalar_t>(), out, max, sum);
  });
  return {out, max, sum};
}

torch::Tensor soft_argmin_backward(torch::Tensor U, torch::Tensor lo, torch::Tensor hi, torch::Tensor wl,
                                   torch::Tensor wh, torch::Tensor out, torch::Tensor max, torch::Tensor sum,
                                   torch::Tensor g) {
  const Taps taps = validated_taps(U, lo, hi, wl, wh);
  check_row_map(out, U, "disparity");
  check_row_map(max, U, "softmax max");
  check_row_map(sum, U, "softmax sum");
  check_row_map(g, U, "gradient");
  auto gU = torch::zeros_like(U);
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "soft_argmin_cpp_backward", [&] {
    backward_impl<scalar_t>(U, taps, wl.data_ptr<scalar_t>(), wh.data_ptr<scalar_t>(), out, max, sum, g, gU);
  });
  return gU;
}

}  // namespace

void register_soft_argmin(pybind11::module& m) {
  m.def("soft_argmin_forward", &soft_argmin_forward, "interpolate along disparity + softmax + expectation (CPU)");
  m.def("soft_argmin_backward", &soft_argmin_backward, "its backward (CPU)");
}
