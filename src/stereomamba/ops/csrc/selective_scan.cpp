// Fused Mamba-1 selective scan for CPU tensors: one sequential pass per (batch, channel),
// state kept in registers/L1, forward and backward. Written for stereomamba from the
// recurrence h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t,  y_t = <C_t, h_t>.
//
// Layouts (all contiguous): u, delta, y: (b, d, L); A: (d, N); B, C: (b, g, L, N) so that one
// token's N values are adjacent. Channel c belongs to group c / (d / g).
// The backward recomputes a channel's states and decays into per-thread (L, N) buffers instead
// of saving them in the forward, so the autograd graph holds only the inputs.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

struct Dims {
  int64_t b, d, L, N, g;
  int64_t per_group() const { return d / g; }
};

Dims dims_of(const torch::Tensor& u, const torch::Tensor& A, const torch::Tensor& B) {
  TORCH_CHECK(u.dim() == 3 && A.dim() == 2 && B.dim() == 4, "selective_scan_cpp: bad ranks");
  Dims s{u.size(0), u.size(1), u.size(2), A.size(1), B.size(1)};
  TORCH_CHECK(s.d % s.g == 0, "selective_scan_cpp: dim not divisible by groups");
  TORCH_CHECK(B.size(2) == s.L && B.size(3) == s.N, "selective_scan_cpp: B must be (b, g, L, N)");
  return s;
}

// One state (N = 1, the tiny model): the loop over n that the general form vectorises is a single
// element, so its exp would be scalar. Instead the decays and inputs of the whole run are computed
// in vectorised passes over t and only the first-order recurrence stays sequential. `work` holds L
// values; with `states`/`decays` (the backward's recompute) those receive h_t and exp(delta_t A).
template <typename T>
void scan_channel_forward_n1(const T* u, const T* delta, T A, const T* B, const T* C, T* y, T* states, T* decays,
                             T* work, int64_t L, T& h) {
  T* a = decays ? decays : work;
  T* hs = states ? states : work;  // may alias a: a[t] is read before h_t overwrites it
#pragma omp simd
  for (int64_t t = 0; t < L; ++t) a[t] = std::exp(delta[t] * A);
  T carry = h;
  for (int64_t t = 0; t < L; ++t) hs[t] = carry = a[t] * carry + delta[t] * u[t] * B[t];
  h = carry;
  if (y) {
#pragma omp simd
    for (int64_t t = 0; t < L; ++t) y[t] = C[t] * hs[t];
  }
}

template <typename T>
void scan_channel_forward(const T* u, const T* delta, const T* A, const T* B, const T* C, T* y, T* states,
                          T* decays, int64_t L, int64_t N, T* h, bool reset) {
  if (reset) {
    for (int64_t n = 0; n < N; ++n) h[n] = T(0);
  }
  for (int64_t t = 0; t < L; ++t) {
    const T dt = delta[t];
    const T du = dt * u[t];
    const T* Bt = B + t * N;
    const T* Ct = C + t * N;
    T acc = T(0);
    if (states) {
      // the backward's recompute: keep h_t and exp(delta_t A) for the reverse pass
      T* st = states + t * N;
      T* dc = decays + t * N;
#pragma omp simd
      for (int64_t n = 0; n < N; ++n) {
        const T a = std::exp(dt * A[n]);
        const T hn = a * h[n] + du * Bt[n];
        h[n] = hn;
        st[n] = hn;
        dc[n] = a;
      }
      continue;
    }
#pragma omp simd reduction(+ : acc)
    for (int64_t n = 0; n < N; ++n) {
      const T hn = std::exp(dt * A[n]) * h[n] + du * Bt[n];
      h[n] = hn;
      acc += Ct[n] * hn;
    }
    if (y) y[t] = acc;
  }
}

// The reverse pass for N = 1: only dL/dh_t = a_{t+1} dL/dh_{t+1} + g_t C_t is sequential; it is
// stored in `carried` and every gradient then follows in one vectorised pass over t. Returns dL/dA.
template <typename T>
T scan_channel_backward_n1(const T* u, const T* delta, T A, const T* B, const T* C, const T* g, const T* hs,
                           const T* a, T* carried, T* gu, T* gdelta, T* gB, T* gC, int64_t L) {
  T next = T(0);  // a_{t+1} dL/dh_{t+1}
  for (int64_t t = L - 1; t >= 0; --t) {
    const T gh = next + g[t] * C[t];
    carried[t] = gh;
    next = a[t] * gh;
  }
  double gA = 0.0;
#pragma omp simd reduction(+ : gA)
  for (int64_t t = 0; t < L; ++t) {
    const T gh = carried[t], dt = delta[t], ut = u[t];
    const T hprev = t > 0 ? hs[t - 1] : T(0);
    gC[t] += g[t] * hs[t];
    gB[t] += gh * dt * ut;
    const T sum_b = gh * B[t];
    const T w = gh * hprev * a[t];  // dL/d(delta_t A)
    gu[t] = dt * sum_b;
    gdelta[t] = ut * sum_b + w * A;
    gA += double(w * dt);
  }
  return T(gA);
}

// Tokens per tile in the forward: every channel of a thread's range advances through one tile
// before the next, so the tile's B/C rows (shared by a group's channels) are reused from cache
// instead of being re-read from memory once per channel at long L.
constexpr int64_t kTile = 256;

template <typename T>
void forward_impl(const torch::Tensor& u, const torch::Tensor& delta, const torch::Tensor& A,
                  const torch::Tensor& B, const torch::Tensor& C, torch::Tensor& y, const Dims& s) {
  const T *pu = u.data_ptr<T>(), *pd = delta.data_ptr<T>(), *pA = A.data_ptr<T>();
  const T *pB = B.data_ptr<T>(), *pC = C.data_ptr<T>();
  T* py = y.data_ptr<T>();
  at::parallel_for(0, s.b * s.d, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> h((end - begin) * s.N, T(0)), work(kTile);
    for (int64_t t0 = 0; t0 < s.L; t0 += kTile) {
      const int64_t len = std::min(kTile, s.L - t0);
      for (int64_t ch = begin; ch < end; ++ch) {
        const int64_t bb = ch / s.d, dd = ch % s.d, gg = dd / s.per_group();
        const int64_t bc = ((bb * s.g + gg) * s.L + t0) * s.N;
        const int64_t off = ch * s.L + t0;
        if (s.N == 1) {
          scan_channel_forward_n1<T>(pu + off, pd + off, pA[dd], pB + bc, pC + bc, py + off, nullptr, nullptr,
                                     work.data(), len, h[ch - begin]);
          continue;
        }
        scan_channel_forward<T>(pu + off, pd + off, pA + dd * s.N, pB + bc, pC + bc, py + off, nullptr, nullptr, len, s.N,
                                h.data() + (ch - begin) * s.N, false);
      }
    }
  });
}

template <typename T>
void backward_impl(const torch::Tensor& u, const torch::Tensor& delta, const torch::Tensor& A,
                   const torch::Tensor& B, const torch::Tensor& C, const torch::Tensor& gy, torch::Tensor& gu,
                   torch::Tensor& gdelta, torch::Tensor& gA_part, torch::Tensor& gB_part, torch::Tensor& gC_part,
                   const Dims& s, int64_t blocks) {
  const T *pu = u.data_ptr<T>(), *pd = delta.data_ptr<T>(), *pA = A.data_ptr<T>();
  const T *pB = B.data_ptr<T>(), *pC = C.data_ptr<T>(), *pg = gy.data_ptr<T>();
  T *pgu = gu.data_ptr<T>(), *pgd = gdelta.data_ptr<T>(), *pgA = gA_part.data_ptr<T>();
  T *pgB = gB_part.data_ptr<T>(), *pgC = gC_part.data_ptr<T>();
  const int64_t per_group = s.per_group();
  const int64_t per_block = (per_group + blocks - 1) / blocks;
  // task = (channel block, batch, group): each task owns its slice of the partial B/C gradients
  at::parallel_for(0, blocks * s.b * s.g, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> states(s.L * s.N), decays(s.L * s.N), h(s.N), gh(s.N), carried(s.N == 1 ? s.L : 0);
    std::vector<double> gA_acc(s.N);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t blk = task / (s.b * s.g), bb = (task / s.g) % s.b, gg = task % s.g;
      const int64_t bc = (bb * s.g + gg) * s.L * s.N;
      const T *Bp = pB + bc, *Cp = pC + bc;
      T* gBp = pgB + blk * s.b * s.g * s.L * s.N + bc;
      T* gCp = pgC + blk * s.b * s.g * s.L * s.N + bc;
      const int64_t c0 = gg * per_group + blk * per_block;
      const int64_t c1 = std::min(c0 + per_block, (gg + 1) * per_group);
      for (int64_t dd = c0; dd < c1; ++dd) {
        const int64_t ch = bb * s.d + dd;
        const T *up = pu + ch * s.L, *dp = pd + ch * s.L, *gp = pg + ch * s.L, *Ap = pA + dd * s.N;
        if (s.N == 1) {
          T h0 = T(0);
          scan_channel_forward_n1<T>(up, dp, Ap[0], Bp, Cp, nullptr, states.data(), decays.data(), nullptr, s.L, h0);
          pgA[ch] = scan_channel_backward_n1<T>(up, dp, Ap[0], Bp, Cp, gp, states.data(), decays.data(), carried.data(),
                                                pgu + ch * s.L, pgd + ch * s.L, gBp, gCp, s.L);
          continue;
        }
        scan_channel_forward<T>(up, dp, Ap, Bp, Cp, nullptr, states.data(), decays.data(), s.L, s.N, h.data(),
                                true);
        for (int64_t n = 0; n < s.N; ++n) {
          gh[n] = T(0);
          gA_acc[n] = 0.0;
        }
        for (int64_t t = s.L - 1; t >= 0; --t) {
          const T dt = dp[t], ut = up[t], g = gp[t];
          const T* Bt = Bp + t * s.N;
          const T* Ct = Cp + t * s.N;
          const T* ht = states.data() + t * s.N;
          const T* at = decays.data() + t * s.N;
          T* gBt = gBp + t * s.N;
          T* gCt = gCp + t * s.N;
          T sum_b = T(0), sum_w = T(0);
          const T dtu = dt * ut;
#pragma omp simd reduction(+ : sum_b, sum_w)
          for (int64_t n = 0; n < s.N; ++n) {
            const T a = at[n];
            const T ghn = gh[n] + g * Ct[n];  // dL/dh_t
            const T hprev = t > 0 ? ht[n - s.N] : T(0);
            gCt[n] += g * ht[n];
            gBt[n] += ghn * dtu;
            sum_b += ghn * Bt[n];
            const T w = ghn * hprev * a;  // dL/d(delta_t A_n)
            sum_w += w * Ap[n];
            gA_acc[n] += double(w * dt);
            gh[n] = a * ghn;  // carried to step t-1
          }
          pgu[ch * s.L + t] = dt * sum_b;
          pgd[ch * s.L + t] = ut * sum_b + sum_w;
        }
        for (int64_t n = 0; n < s.N; ++n) pgA[ch * s.N + n] = T(gA_acc[n]);
      }
    }
  });
}

torch::Tensor scan_forward(torch::Tensor u, torch::Tensor delta, torch::Tensor A, torch::Tensor B, torch::Tensor C) {
  const Dims s = dims_of(u, A, B);
  auto y = torch::empty_like(u);
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "selective_scan_cpp_forward",
                             [&] { forward_impl<scalar_t>(u, delta, A, B, C, y, s); });
  return y;
}

std::vector<torch::Tensor> scan_backward(torch::Tensor u, torch::Tensor delta, torch::Tensor A, torch::Tensor B,
                                         torch::Tensor C, torch::Tensor gy) {
  const Dims s = dims_of(u, A, B);
  // enough tasks to keep every thread busy even when batch * groups is small
  const int64_t want = (2 * at::get_num_threads() + s.b * s.g - 1) / (s.b * s.g);
  const int64_t blocks = std::max<int64_t>(1, std::min<int64_t>(s.per_group(), want));
  auto gu = torch::empty_like(u);
  auto gdelta = torch::empty_like(delta);
  auto gA_part = torch::empty({s.b, s.d, s.N}, u.options());
  auto gB_part = torch::zeros({blocks, s.b, s.g, s.L, s.N}, u.options());
  auto gC_part = torch::zeros({blocks, s.b, s.g, s.L, s.N}, u.options());
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "selective_scan_cpp_backward", [&] {
    backward_impl<scalar_t>(u, delta, A, B, C, gy, gu, gdelta, gA_part, gB_part, gC_part, s, blocks);
  });
  return {gu, gdelta, gA_part.sum(0), gB_part.sum(0), gC_part.sum(0)};
}

}  // namespace

void register_ssd(pybind11::module& m);  // csrc/ssd.cpp
void register_soft_argmin(pybind11::module& m);  // csrc/soft_argmin.cpp
void register_depth_taps(pybind11::module& m);  // csrc/depth_taps.cpp
void register_batch_norm(pybind11::module& m);  // csrc/batch_norm.cpp
void register_gwc_volume(pybind11::module& m);  // csrc/gwc_volume.cpp

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  register_ssd(m);
  register_soft_argmin(m);
  register_depth_taps(m);
  register_batch_norm(m);
  register_gwc_volume(m);
  m.def("forward", &scan_forward, "selective scan forward (CPU)");
  m.def("backward", &scan_backward, "selective scan backward (CPU)");
}
