// Training-mode batch normalisation of channels-last tensors viewed as (M, C) rows, C innermost.
// Written for stereomamba.
//
// PyTorch's CPU kernel for a channels-last 3D input with few channels (the 3D head's 8) spends
// ~4x longer in the backward than on the contiguous layout; these loops are memory-bound instead.
// Reductions run over fixed chunks of rows, each summed in double and combined in chunk order, so
// results do not depend on the thread count. The variance comes from double sums shifted by the
// first row (as exact as PyTorch's Welford form for float data).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

constexpr int64_t kRows = 2048;  // rows per reduction chunk

// sums[k*C + c] over chunk k of f(row, c); the chunk results are then added in order
template <typename T, typename F>
std::vector<double> column_sums(int64_t M, int64_t C, int64_t slots, F&& row_terms) {
  const int64_t chunks = (M + kRows - 1) / kRows;
  std::vector<double> partial(static_cast<size_t>(chunks * slots * C), 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      double* acc = partial.data() + k * slots * C;
      for (int64_t r = k * kRows, stop = std::min(M, (k + 1) * kRows); r < stop; ++r) row_terms(r, acc);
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

void check_vector(const torch::Tensor& t, int64_t C, const torch::Tensor& like, const char* what) {
  TORCH_CHECK(t.device().is_cpu() && t.dim() == 1 && t.size(0) == C && t.is_contiguous() &&
                  t.scalar_type() == like.scalar_type(),
              "batch_norm_rows: ", what, " must be a contiguous CPU vector of ", C, " values of the input's dtype");
}

// y: the output rows, written in place (a view of a channels-last tensor the caller owns)
std::vector<torch::Tensor> batch_norm_rows_forward(torch::Tensor x, torch::Tensor weight, torch::Tensor bias,
                                                   double eps, torch::Tensor y) {
  check_rows(x, "input");
  check_rows(y, "output");
  TORCH_CHECK(y.sizes() == x.sizes() && y.scalar_type() == x.scalar_type(), "batch_norm_rows: output and input differ");
  const int64_t M = x.size(0), C = x.size(1);
  TORCH_CHECK(M > 0, "batch_norm_rows: the input has no rows");
  check_vector(weight, C, x, "weight");
  check_vector(bias, C, x, "bias");
  auto mean = torch::empty({C}, x.options()), invstd = torch::empty({C}, x.options());
  auto var = torch::empty({C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "batch_norm_rows_forward", [&] {
    const scalar_t* X = x.data_ptr<scalar_t>();
    // one pass of shifted sums: with the first row as the shift, sum (x - K) and sum (x - K)^2
    // in double lose nothing for float data (the shift is within the data's spread of the mean)
    std::vector<double> K(X, X + C);
    const auto sums = column_sums<scalar_t>(M, C, 2, [&](int64_t r, double* acc) {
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
    std::vector<scalar_t> scale(C), shift(C);
    const scalar_t *w = weight.data_ptr<scalar_t>(), *b = bias.data_ptr<scalar_t>();
    for (int64_t c = 0; c < C; ++c) {
      const double v = variance[c], is = 1.0 / std::sqrt(v + eps);
      mean.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(mu[c]);
      var.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(v);
      invstd.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(is);
      scale[c] = static_cast<scalar_t>(is * w[c]);
      shift[c] = static_cast<scalar_t>(b[c] - mu[c] * is * w[c]);
    }
    scalar_t* Y = y.data_ptr<scalar_t>();
    at::parallel_for(0, M, kRows, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t* row = X + r * C;
        scalar_t* out = Y + r * C;
        _Pragma("omp simd")
        for (int64_t c = 0; c < C; ++c) out[c] = row[c] * scale[c] + shift[c];
      }
    });
  });
  return {mean, var, invstd};
}

std::vector<torch::Tensor> batch_norm_rows_backward(torch::Tensor g, torch::Tensor x, torch::Tensor mean,
                                                    torch::Tensor invstd, torch::Tensor weight) {
  check_rows(g, "gradient");
  check_rows(x, "input");
  TORCH_CHECK(g.sizes() == x.sizes(), "batch_norm_rows: gradient and input shapes differ");
  const int64_t M = x.size(0), C = x.size(1);
  check_vector(mean, C, x, "mean");
  check_vector(invstd, C, x, "invstd");
  check_vector(weight, C, x, "weight");
  auto gx = torch::empty_like(x);
  auto gw = torch::empty({C}, x.options()), gb = torch::empty({C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "batch_norm_rows_backward", [&] {
    const scalar_t *X = x.data_ptr<scalar_t>(), *G = g.data_ptr<scalar_t>();
    const scalar_t *mu = mean.data_ptr<scalar_t>(), *is = invstd.data_ptr<scalar_t>(), *w = weight.data_ptr<scalar_t>();
    // slot 0: sum g; slot 1: sum g * (x - mean)
    const auto sums = column_sums<scalar_t>(M, C, 2, [&](int64_t r, double* acc) {
      const scalar_t *row = X + r * C, *grow = G + r * C;
      for (int64_t c = 0; c < C; ++c) {
        acc[c] += grow[c];
        acc[C + c] += static_cast<double>(grow[c]) * (row[c] - mu[c]);
      }
    });
    // gx = (g - mean(g) - xhat * mean(g xhat)) * invstd * w, with xhat = (x - mean) * invstd
    std::vector<scalar_t> a(C), k(C), offset(C);
    for (int64_t c = 0; c < C; ++c) {
      const double sum_g = sums[c], sum_gxhat = sums[C + c] * is[c];
      gb.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(sum_g);
      gw.data_ptr<scalar_t>()[c] = static_cast<scalar_t>(sum_gxhat);
      const double scale = static_cast<double>(is[c]) * w[c];
      const double slope = sum_gxhat / static_cast<double>(M) * is[c];  // times (x - mean)
      a[c] = static_cast<scalar_t>(scale);
      k[c] = static_cast<scalar_t>(scale * slope);
      offset[c] = static_cast<scalar_t>(scale * (sum_g / static_cast<double>(M)));
    }
    scalar_t* GX = gx.data_ptr<scalar_t>();
    at::parallel_for(0, M, kRows, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t *row = X + r * C, *grow = G + r * C;
        scalar_t* out = GX + r * C;
        _Pragma("omp simd")
        for (int64_t c = 0; c < C; ++c) out[c] = a[c] * grow[c] - k[c] * (row[c] - mu[c]) - offset[c];
      }
    });
  });
  return {gx, gw, gb};
}

}  // namespace

void register_batch_norm(pybind11::module& m) {
  m.def("batch_norm_rows_forward", &batch_norm_rows_forward, "training batch norm of (M, C) rows (CPU)");
  m.def("batch_norm_rows_backward", &batch_norm_rows_backward, "its backward (CPU)");
}
