// Group-wise correlation cost volume (GwcNet) and its gradient, for CPU tensors.
// Written for stereomamba (stereomamba/models/aggregation.py: build_gwc_volume).
//
// Channels-last layouts. left, right: (b, H, W, C); volume: (b, D, H, W, G), C = G * cg:
//     volume[n, d, y, x, g] = (1/cg) sum_{k < cg} left[n, y, x, g*cg + k] * right[n, y, x - d, g*cg + k]
// for x >= d, 0 otherwise. The volume comes out channels-last-3d, the layout of the 3D head's
// kernels. PyTorch's loop over disparities (one broadcast product, one group mean and one
// strided write per level, then a layout copy) and its backward move far more memory than
// the D*W*C multiply-adds per image row need: ~150 ms forward+backward for the tiny model's
// 16 levels at 64x128, 64 channels.
//
// One task per image row (n, y): the row's W*C features of both views stay in L1/L2, and every
// output element, forward and backward, is written by exactly one task (no atomics).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

namespace {

void check_features(const torch::Tensor& t, const char* what) {
  TORCH_CHECK(t.device().is_cpu(), "gwc_volume: ", what, " must be a CPU tensor");
  TORCH_CHECK(t.dim() == 4, "gwc_volume: ", what, " must be (b, H, W, C), got ", t.dim(), " dimensions");
  TORCH_CHECK(t.is_contiguous(), "gwc_volume: ", what, " must be contiguous");
}

void check_groups(int64_t channels, int64_t groups, int64_t levels) {
  TORCH_CHECK(groups >= 1 && channels % groups == 0, "gwc_volume: ", channels,
              " channels cannot be split into ", groups, " groups");
  TORCH_CHECK(levels >= 1, "gwc_volume: levels must be >= 1, got ", levels);
}

// A row's features regrouped (x, k, g) from (x, g*cg + k), and back: the group sums then run over g,
// contiguous, so they vectorise across groups instead of reducing cg values one by one.
template <typename T>
void group_minor(const T* row, T* out, int64_t W, int64_t G, int64_t per) {
  for (int64_t x = 0; x < W; ++x)
    for (int64_t g = 0; g < G; ++g)
      for (int64_t k = 0; k < per; ++k) out[(x * per + k) * G + g] = row[x * G * per + g * per + k];
}

template <typename T>
void group_major(const T* minor, T* row, int64_t W, int64_t G, int64_t per) {
  for (int64_t x = 0; x < W; ++x)
    for (int64_t g = 0; g < G; ++g)
      for (int64_t k = 0; k < per; ++k) row[x * G * per + g * per + k] = minor[(x * per + k) * G + g];
}

template <typename T>
void volume_forward(const T* left, const T* right, T* out, int64_t b, int64_t H, int64_t W, int64_t C,
                    int64_t D, int64_t G) {
  const int64_t per = C / G;
  const T inv = T(1) / T(per);
  at::parallel_for(0, b * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> l_minor(W * C), r_minor(W * C), sum(G);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t n = row / H, y = row % H;
      group_minor(left + row * W * C, l_minor.data(), W, G, per);
      group_minor(right + row * W * C, r_minor.data(), W, G, per);
      for (int64_t d = 0; d < D; ++d) {
        T* o = out + ((n * D + d) * H + y) * W * G;
        const int64_t first = std::min(d, W);
        std::fill(o, o + first * G, T(0));
        for (int64_t x = first; x < W; ++x) {
          const T* l = l_minor.data() + x * C;
          const T* r = r_minor.data() + (x - d) * C;
          std::fill(sum.begin(), sum.end(), T(0));  // summed here, so the volume is written once
          for (int64_t k = 0; k < per; ++k) {
#pragma omp simd
            for (int64_t g = 0; g < G; ++g) sum[g] += l[k * G + g] * r[k * G + g];
          }
#pragma omp simd
          for (int64_t g = 0; g < G; ++g) o[x * G + g] = sum[g] * inv;
        }
      }
    }
  });
}

// grad_left[x, c]  = (1/cg) sum_d grad[d, x, g(c)]     * right[x - d, c]   (d <= x)
// grad_right[x, c] = (1/cg) sum_d grad[d, x + d, g(c)] * left[x + d, c]    (x + d < W)
template <typename T>
void volume_backward(const T* grad, const T* left, const T* right, T* grad_left, T* grad_right, int64_t b,
                     int64_t H, int64_t W, int64_t C, int64_t D, int64_t G) {
  const int64_t per = C / G;
  const T inv = T(1) / T(per);
  at::parallel_for(0, b * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> l_minor(W * C), r_minor(W * C), gl_minor(W * C), gr_minor(W * C), scaled(G);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t n = row / H, y = row % H;
      group_minor(left + row * W * C, l_minor.data(), W, G, per);
      group_minor(right + row * W * C, r_minor.data(), W, G, per);
      std::fill(gl_minor.begin(), gl_minor.end(), T(0));
      std::fill(gr_minor.begin(), gr_minor.end(), T(0));
      for (int64_t d = 0; d < std::min(D, W); ++d) {
        const T* g_level = grad + ((n * D + d) * H + y) * W * G;
        for (int64_t x = d; x < W; ++x) {
#pragma omp simd
          for (int64_t g = 0; g < G; ++g) scaled[g] = g_level[x * G + g] * inv;
          const T* l = l_minor.data() + x * C;
          const T* r = r_minor.data() + (x - d) * C;
          T* gl = gl_minor.data() + x * C;
          T* gr = gr_minor.data() + (x - d) * C;
          for (int64_t k = 0; k < per; ++k) {
#pragma omp simd
            for (int64_t g = 0; g < G; ++g) {
              gl[k * G + g] += scaled[g] * r[k * G + g];
              gr[k * G + g] += scaled[g] * l[k * G + g];
            }
          }
        }
      }
      group_major(gl_minor.data(), grad_left + row * W * C, W, G, per);
      group_major(gr_minor.data(), grad_right + row * W * C, W, G, per);
    }
  });
}

torch::Tensor gwc_volume_forward(torch::Tensor left, torch::Tensor right, int64_t levels, int64_t groups) {
  check_features(left, "left (b, H, W, C)");
  check_features(right, "right (b, H, W, C)");
  TORCH_CHECK(left.sizes() == right.sizes(), "gwc_volume: left ", left.sizes(), " and right ", right.sizes(),
              " differ in shape");
  TORCH_CHECK(left.scalar_type() == right.scalar_type(), "gwc_volume: left and right differ in dtype");
  const int64_t b = left.size(0), H = left.size(1), W = left.size(2), C = left.size(3);
  check_groups(C, groups, levels);
  auto out = torch::empty({b, levels, H, W, groups}, left.options());
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "gwc_volume_forward", [&] {
    volume_forward<scalar_t>(left.data_ptr<scalar_t>(), right.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), b, H,
                             W, C, levels, groups);
  });
  return out;
}

std::vector<torch::Tensor> gwc_volume_backward(torch::Tensor grad, torch::Tensor left, torch::Tensor right) {
  check_features(left, "left (b, H, W, C)");
  check_features(right, "right (b, H, W, C)");
  TORCH_CHECK(grad.device().is_cpu() && grad.is_contiguous() && grad.dim() == 5,
              "gwc_volume: the gradient must be a contiguous CPU tensor (b, D, H, W, G)");
  TORCH_CHECK(left.sizes() == right.sizes() && left.scalar_type() == right.scalar_type() &&
              grad.scalar_type() == left.scalar_type(), "gwc_volume: gradient, left and right do not match");
  const int64_t b = left.size(0), H = left.size(1), W = left.size(2), C = left.size(3);
  const int64_t D = grad.size(1), G = grad.size(4);
  TORCH_CHECK(grad.size(0) == b && grad.size(2) == H && grad.size(3) == W, "gwc_volume: gradient ", grad.sizes(),
              " does not fit features ", left.sizes());
  check_groups(C, G, D);
  auto grad_left = torch::empty_like(left);
  auto grad_right = torch::empty_like(right);
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "gwc_volume_backward", [&] {
    volume_backward<scalar_t>(grad.data_ptr<scalar_t>(), left.data_ptr<scalar_t>(), right.data_ptr<scalar_t>(),
                              grad_left.data_ptr<scalar_t>(), grad_right.data_ptr<scalar_t>(), b, H, W, C, D, G);
  });
  return {grad_left, grad_right};
}

}  // namespace

void register_gwc_volume(pybind11::module& m) {
  m.def("gwc_volume_forward", &gwc_volume_forward, "group-wise correlation volume, channels last (CPU)");
  m.def("gwc_volume_backward", &gwc_volume_backward, "gradients of the group-wise correlation volume (CPU)");
}
