// Depth-tap gather for 3D convolutions computed as 2D ones (stereomamba/models/aggregation.py).
// Written for stereomamba.
//
// Channels-last layouts. x: (b, d, P, c), P = H*W pixels. Output slice j, tap t reads input slice
// i = j*step + offset[t], or zeros where i falls outside [0, d):
//     taps[b, j, p, t, :] = x[b, i, p, :]
// so a pixel's T*c values are contiguous and the result is the channels-last input of one conv2d
// with T*c channels. PyTorch's strided copies move 8 floats per inner loop here and are ~5x slower
// than this plain loop. The backward sums every tap back into its slice (a gather over the taps,
// so each output element is written once: no atomics, no zero fill).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

namespace {

constexpr int64_t kGrain = 1024;  // pixels per task

void check_geometry(const torch::Tensor& t, int64_t dims, const char* what) {
  TORCH_CHECK(t.device().is_cpu(), "depth_taps: ", what, " must be a CPU tensor");
  TORCH_CHECK(t.dim() == dims, "depth_taps: ", what, " must have ", dims, " dimensions, got ", t.dim());
  TORCH_CHECK(t.is_contiguous(), "depth_taps: ", what, " must be contiguous");
}

// Tasks are (slice, pixel chunk) pairs; inside one, each tap is a run of c-value copies between
// two fixed strides (no per-element index arithmetic: int64 divisions per element cost more than
// the copies themselves). body(batch, slice, first pixel, end pixel) runs once per task.
template <typename F>
void for_each_slice_chunk(int64_t b, int64_t slices, int64_t P, F&& body) {
  const int64_t chunks = (P + kGrain - 1) / kGrain;
  at::parallel_for(0, b * slices * chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t row = task / chunks, p0 = (task % chunks) * kGrain;
      body(row / slices, row % slices, p0, std::min(P, p0 + kGrain));
    }
  });
}

template <typename T>
void gather(const T* x, T* out, int64_t b, int64_t d, int64_t n, int64_t P, int64_t c,
            const std::vector<int64_t>& offsets, int64_t step) {
  const int64_t taps = static_cast<int64_t>(offsets.size());
  for_each_slice_chunk(b, n, P, [&](int64_t batch, int64_t j, int64_t p0, int64_t p1) {
    for (int64_t t = 0; t < taps; ++t) {
      T* dst = out + ((batch * n + j) * P * taps + t) * c;
      const int64_t i = j * step + offsets[t];
      if (i < 0 || i >= d) {
        for (int64_t p = p0; p < p1; ++p) std::fill(dst + p * taps * c, dst + p * taps * c + c, T(0));
        continue;
      }
      const T* src = x + (batch * d + i) * P * c;
      for (int64_t p = p0; p < p1; ++p) {
        T* o = dst + p * taps * c;
        const T* v = src + p * c;
#pragma omp simd
        for (int64_t k = 0; k < c; ++k) o[k] = v[k];
      }
    }
  });
}

template <typename T>
void scatter(const T* grad, T* gx, int64_t b, int64_t d, int64_t n, int64_t P, int64_t c,
             const std::vector<int64_t>& offsets, int64_t step) {
  const int64_t taps = static_cast<int64_t>(offsets.size());
  for_each_slice_chunk(b, d, P, [&](int64_t batch, int64_t i, int64_t p0, int64_t p1) {
    T* dst = gx + (batch * d + i) * P * c;
    std::fill(dst + p0 * c, dst + p1 * c, T(0));
    for (int64_t t = 0; t < taps; ++t) {
      const int64_t shifted = i - offsets[t];  // = j * step for the output slice j that read i
      if (shifted < 0 || shifted % step != 0 || shifted / step >= n) continue;
      const T* src = grad + ((batch * n + shifted / step) * P * taps + t) * c;
      for (int64_t p = p0; p < p1; ++p) {
        T* o = dst + p * c;
        const T* v = src + p * taps * c;
#pragma omp simd
        for (int64_t k = 0; k < c; ++k) o[k] += v[k];
      }
    }
  });
}

void check_taps(const std::vector<int64_t>& offsets, int64_t step, int64_t n) {
  TORCH_CHECK(!offsets.empty(), "depth_taps: at least one tap offset is needed");
  TORCH_CHECK(step >= 1, "depth_taps: step must be >= 1, got ", step);
  TORCH_CHECK(n >= 1, "depth_taps: the output needs at least one slice, got ", n);
}

torch::Tensor depth_taps_forward(torch::Tensor x, std::vector<int64_t> offsets, int64_t step, int64_t n) {
  check_geometry(x, 4, "input (b, d, P, c)");
  check_taps(offsets, step, n);
  const int64_t b = x.size(0), d = x.size(1), P = x.size(2), c = x.size(3);
  const int64_t taps = static_cast<int64_t>(offsets.size());
  auto out = torch::empty({b, n, P, taps, c}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "depth_taps_forward", [&] {
    gather<scalar_t>(x.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), b, d, n, P, c, offsets, step);
  });
  return out;
}

torch::Tensor depth_taps_backward(torch::Tensor grad, std::vector<int64_t> offsets, int64_t step, int64_t d) {
  check_geometry(grad, 5, "gradient (b, n, P, taps, c)");
  const int64_t b = grad.size(0), n = grad.size(1), P = grad.size(2), c = grad.size(4);
  check_taps(offsets, step, n);
  TORCH_CHECK(grad.size(3) == static_cast<int64_t>(offsets.size()), "depth_taps: gradient has ", grad.size(3),
              " taps, expected ", offsets.size());
  TORCH_CHECK(d >= 1, "depth_taps: input depth must be >= 1, got ", d);
  auto gx = torch::empty({b, d, P, c}, grad.options());
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "depth_taps_backward", [&] {
    scatter<scalar_t>(grad.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(), b, d, n, P, c, offsets, step);
  });
  return gx;
}

}  // namespace

void register_depth_taps(pybind11::module& m) {
  m.def("depth_taps_forward", &depth_taps_forward, "gather the depth taps of a folded 3D convolution (CPU)");
  m.def("depth_taps_backward", &depth_taps_backward, "sum the taps' gradients back into their slices (CPU)");
}
