// Training-mode batch normalisation of channels-last tensors viewed as (M, C) rows, C innermost.
// Written for stereomamba.
//
// PyTorch's CPU kernel for a channels-last 3D input with few channels (the 3D head's 8) spends
// ~4x longer in the backward than on the contiguous layout; these loops are memory-bound instead.
// Reductions run over fixed chunks of rows, each summed in double and combined in chunk order, so
// results do not depend on the thread count. The variance comes from double sums shifted by the
// first row (as exact as PyTorch's Welford form for float data).
//
// Two fusions for the 3D head (stereomamba/models/aggregation.py, ConvBN3d):
// - relu: y = max(0, bn(x)). The backward recomputes the mask from x, which it reads anyway.
// - slots G > 1: x holds the rows of a folded convolution that computed G depth slices per 2D
//   sample, in (plane q, pixel p, slot s) order; y is written channels-last-3d, depth slice
//   q*G + s, i.e. row (q*G + s)*P + p. Statistics do not depend on row order, so the reorder
//   that would otherwise be its own copy (forward and backward) happens in the normalisation.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

constexpr int64_t kRows = 2048;  // rows per reduction chunk

// Row r of x (slot order, see above) is row depth_row of y and of its gradient.
struct RowOrder {
  int64_t slots = 1, pixels = 1;
  // f(r, depth_row) for r in [r0, r1), stepping the indices instead of dividing per row
  template <typename F>
  void for_rows(int64_t r0, int64_t r1, F&& f) const {
    if (slots == 1) {
      for (int64_t r = r0; r < r1; ++r) f(r, r);
      return;
    }
    int64_t s = r0 % slots, p = (r0 / slots) % pixels, q = r0 / slots / pixels;
    for (int64_t r = r0; r < r1; ++r) {
      f(r, (q * slots + s) * pixels + p);
      if (++s == slots) {
        s = 0;
        if (++p == pixels) p = 0, ++q;
      }
    }
  }
};

// sums[k*C + c] over chunk k of the terms row_terms(r, depth_row, acc) adds; the chunk results
// are then added in order
template <typename T, typename F>
std::vector<double> column_sums(int64_t M, int64_t C, int64_t slots, const RowOrder& order, F&& row_terms) {
  const int64_t chunks = (M + kRows - 1) / kRows;
  std::vector<double> partial(static_cast<size_t>(chunks * slots * C), 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      double* acc = partial.data() + k * slots * C;
      order.for_rows(k * kRows, std::min(M, (k + 1) * kRows), [&](int64_t r, int64_t o) { row_terms(r, o, acc); });
    }
  });
  std::vector<double> total(static_cast<size_t>(slots * C), 0.0);
  for (int64_t k = 0; k < chunks; ++k)
    for (int64_t i = 0; i < slots * C; ++i) total[i] += partial[k * slots * C + i];
  return total;
}

void check_rows(const torch::Tensor& t, const char* what) {
  TORCH_CHECK(t.device().is_cpu() && t.dim() == 2 && t.is_contiguous(), "batch_norm_rows: ", what,
              " must be a contiguous CPU (M, C) tensor");
}

// y = x * scale + shift, from the stored (rounded) statistics, so forward and backward agree exactly
template <typename T>
void affine_map(const T* mean, const T* invstd, const T* weight, const T* bias, int64_t C, T* scale, T* shift) {
  for (int64_t c = 0; c < C; ++c) {
    const double sc = static_cast<double>(invstd[c]) * weight[c];
    scale[c] = static_cast<T>(sc);
    shift[c] = static_cast<T>(bias[c] - static_cast<double>(mean[c]) * sc);
  }
}

RowOrder row_order(int64_t M, int64_t slots, int64_t pixels) {
  TORCH_CHECK(slots >= 1 && pixels >= 1 && M % (slots * pixels) == 0, "batch_norm_rows: ", M,
              " rows are no whole number of planes of ", pixels, " pixels x ", slots, " slots");
  return RowOrder{slots, pixels};
}

void check_vector(const torch::Tensor& t, int64_t C, const torch::Tensor& like, const char* what) {
  TORCH_CHECK(t.device().is_cpu() && t.dim() == 1 && t.size(0) == C && t.is_contiguous() &&
                  t.scalar_type() == like.scalar_type(),
              "batch_norm_rows: ", what, " must be a contiguous CPU vector of ", C, " values of the input's dtype");
}

// y rows (in order's depth order) = x rows * scale + shift, or its max with 0
template <typename T>
void normalise_rows(const T* X, T* Y, const T* scale, const T* shift, int64_t M, int64_t C, const RowOrder& order,
                    bool relu) {
  at::parallel_for(0, M, kRows, [&](int64_t begin, int64_t end) {
    order.for_rows(begin, end, [&](int64_t r, int64_t o) {
      const T* row = X + r * C;
      T* out = Y + o * C;
      if (relu) {
        _Pragma("omp simd")
        for (int64_t c = 0; c < C; ++c) out[c] = std::max(row[c] * scale[c] + shift[c], T(0));
      } else {
        _Pragma("omp simd")
        for (int64_t c = 0; c < C; ++c) out[c] = row[c] * scale[c] + shift[c];
      }
    });
  });
}

// y: the output rows, written in place (a view of a channels-last tensor the caller owns)
std::vector<torch::Tensor> batch_norm_rows_forward(torch::Tensor x, torch::Tensor weight, torch::Tensor bias,
                                                   double eps, torch::Tensor y, int64_t slots, int64_t pixels,
                                                   bool relu) {
  check_rows(x, "input");
  check_rows(y, "output");
  TORCH_CHECK(y.sizes() == x.sizes() && y.scalar_type() == x.scalar_type(), "batch_norm_rows: output and input differ");
  const int64_t M = x.size(0), C = x.size(1);
  TORCH_CHECK(M > 0, "batch_norm_rows: the input has no rows");
  check_vector(weight, C, x, "weight");
  check_vector(bias, C, x, "bias");
  const RowOrder order = row_order(M, slots, pixels);
  auto mean = torch::empty({C}, x.options()), invstd = torch::empty({C}, x.options());
  auto var = torch::empty({C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "batch_norm_rows_forward", [&] {
    const scalar_t* X = x.data_ptr<scalar_t>();
    // one pass of shifted sums: with the first row as the shift, sum (x - K) and sum (x - K)^2
    // in double lose nothing for float data (the shift is within the data's spread of the mean)
    std::vector<double> K(X, X + C);
    const auto sums = column_sums<scalar_t>(M, C, 2, RowOrder{}, [&](int64_t r, int64_t, double* acc) {
      const scalar_t* row = X + r * C;
      for (int64_t c = 0; c < C; ++c) {
        const double dev = row[c] - K[c];
        acc[c] += dev;
        acc[C + c] += dev * dev;
      }
    });
    std::vector<double> mu(C), variance(C);
    for (int64_t c = 0; c < C; ++c) {
      const double shifted_mean = sums[c] / static_cast<double>(M);
      mu[c] = K[c] + shifted_mean;
      variance[c] = std::max(0.0, sums[C + c] / static_cast<double>(M) - shifted_mean * shifted_mean);
    }
    for (int64_t c = 0; c < C; ++c) {
      const double v = variance[c], is = 1.0 / std::sqrt(v + eps);
      mean.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(mu[c]);
      var.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(v);
      invstd.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(is);
    }
    std::vector<scalar_t> scale(C), shift(C);
    affine_map(mean.data_ptr<scalar_t>(), invstd.data_ptr<scalar_t>(), weight.data_ptr<scalar_t>(),
               bias.data_ptr<scalar_t>(), C, scale.data(), shift.data());
    normalise_rows(X, y.data_ptr<scalar_t>(), scale.data(), shift.data(), M, C, order, relu);
  });
  return {mean, var, invstd};
}

// Eval mode: y = x * scale + shift (relu: its max with 0), scale and shift from the running
// statistics; PyTorch's CPU kernel runs at about a third of memory speed on channels-last-3d
// inputs with 8 channels (45 ms for the default model's 24x256x320 volumes, 2026-12-16).
void batch_norm_rows_apply(torch::Tensor x, torch::Tensor scale, torch::Tensor shift, torch::Tensor y, bool relu) {
  check_rows(x, "input");
  check_rows(y, "output");
  TORCH_CHECK(y.sizes() == x.sizes() && y.scalar_type() == x.scalar_type(), "batch_norm_rows: output and input differ");
  const int64_t M = x.size(0), C = x.size(1);
  check_vector(scale, C, x, "scale");
  check_vector(shift, C, x, "shift");
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "batch_norm_rows_apply", [&] {
    normalise_rows(x.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(), scale.data_ptr<scalar_t>(),
                   shift.data_ptr<scalar_t>(), M, C, RowOrder{}, relu);
  });
}

template <typename T>
struct BackwardArgs {
  const T *G, *X, *mu, *is, *w, *bias;
  T *GX, *gw, *gb;
  int64_t M, C;
};

// the gradient behind the relu: g where the forward's output was positive
template <bool kRelu, typename T>
inline T gate(T x, T scale, T shift, T g) {
  if constexpr (kRelu) return x * scale + shift > T(0) ? g : T(0);
  else return g;
}

template <bool kRelu, typename T>
void backward_rows(const BackwardArgs<T>& p, const RowOrder& order) {
  const int64_t M = p.M, C = p.C;
  // the forward's affine map, bit for bit, for the relu mask
  std::vector<T> scale(C), shift(C);
  affine_map(p.mu, p.is, p.w, p.bias, C, scale.data(), shift.data());
  // slot 0: sum g; slot 1: sum g * (x - mean), with g the gradient behind the relu
  const auto sums = column_sums<T>(M, C, 2, order, [&](int64_t r, int64_t o, double* acc) {
    const T *row = p.X + r * C, *grow = p.G + o * C;
    _Pragma("omp simd")
    for (int64_t c = 0; c < C; ++c) {
      const T gc = gate<kRelu>(row[c], scale[c], shift[c], grow[c]);
      acc[c] += gc;
      acc[C + c] += static_cast<double>(gc) * (row[c] - p.mu[c]);
    }
  });
  // gx = (g - mean(g) - xhat * mean(g xhat)) * invstd * w, with xhat = (x - mean) * invstd
  std::vector<T> a(C), k(C), offset(C);
  for (int64_t c = 0; c < C; ++c) {
    const double sum_g = sums[c], sum_gxhat = sums[C + c] * p.is[c];
    p.gb[c] = static_cast<T>(sum_g);
    p.gw[c] = static_cast<T>(sum_gxhat);
    const double gain = static_cast<double>(p.is[c]) * p.w[c];
    const double slope = sum_gxhat / static_cast<double>(M) * p.is[c];  // times (x - mean)
    a[c] = static_cast<T>(gain);
    k[c] = static_cast<T>(gain * slope);
    offset[c] = static_cast<T>(gain * (sum_g / static_cast<double>(M)));
  }
  at::parallel_for(0, M, kRows, [&](int64_t begin, int64_t end) {
    order.for_rows(begin, end, [&](int64_t r, int64_t o) {
      const T *row = p.X + r * C, *grow = p.G + o * C;
      T* out = p.GX + r * C;
      _Pragma("omp simd")
      for (int64_t c = 0; c < C; ++c)
        out[c] = a[c] * gate<kRelu>(row[c], scale[c], shift[c], grow[c]) - k[c] * (row[c] - p.mu[c]) - offset[c];
    });
  });
}

// g: the gradient of y's rows (depth order); x, and the returned input gradient, in x's order.
// With relu, bias is needed to recompute the mask y > 0 from x.
std::vector<torch::Tensor> batch_norm_rows_backward(torch::Tensor g, torch::Tensor x, torch::Tensor mean,
                                                    torch::Tensor invstd, torch::Tensor weight, torch::Tensor bias,
                                                    int64_t slots, int64_t pixels, bool relu) {
  check_rows(g, "gradient");
  check_rows(x, "input");
  TORCH_CHECK(g.sizes() == x.sizes(), "batch_norm_rows: gradient and input shapes differ");
  const int64_t M = x.size(0), C = x.size(1);
  check_vector(mean, C, x, "mean");
  check_vector(invstd, C, x, "invstd");
  check_vector(weight, C, x, "weight");
  check_vector(bias, C, x, "bias");
  const RowOrder order = row_order(M, slots, pixels);
  auto gx = torch::empty_like(x);
  auto gw = torch::empty({C}, x.options()), gb = torch::empty({C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "batch_norm_rows_backward", [&] {
    const BackwardArgs<scalar_t> args{g.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), mean.data_ptr<scalar_t>(),
                                      invstd.data_ptr<scalar_t>(), weight.data_ptr<scalar_t>(),
                                      bias.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(), gw.data_ptr<scalar_t>(),
                                      gb.data_ptr<scalar_t>(), M, C};
    if (relu) backward_rows<true>(args, order);
    else backward_rows<false>(args, order);
  });
  return {gx, gw, gb};
}

}  // namespace

void register_batch_norm(pybind11::module& m) {
  m.def("batch_norm_rows_forward", &batch_norm_rows_forward, "training batch norm of (M, C) rows (CPU)");
  m.def("batch_norm_rows_backward", &batch_norm_rows_backward, "its backward (CPU)");
  m.def("batch_norm_rows_apply", &batch_norm_rows_apply, "eval batch norm of (M, C) rows, given scale and shift (CPU)");
}
