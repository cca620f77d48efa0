// Fused Mamba-2 SSD (scalar decay per head) for CPU tensors: one sequential pass per
// (batch, head) with the P x N state in cache, forward and backward. Written for stereomamba
// from the recurrence h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t^T,  y_t = h_t C_t.
//
// Layouts (contiguous, as the public API takes them): x, y: (b, L, h, P); dt: (b, L, h);
// A: (h,); B, C: (b, L, g, N); head k belongs to group k / (h / g).
// The forward keeps the state entering every kSegment-token segment (when a backward will
// follow); the backward recomputes one segment at a time from it while walking backwards, so
// the extra memory is O(L/kSegment * P * N) per head.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int64_t kSegment = 64;
constexpr int64_t kTile = 256;  // multiple of kSegment

struct Dims {
  int64_t b, L, h, P, g, N;
  int64_t per_group() const { return h / g; }
};

Dims dims_of(const torch::Tensor& x, const torch::Tensor& B) {
  TORCH_CHECK(x.dim() == 4 && B.dim() == 4, "ssd_cpp: bad ranks");
  Dims s{x.size(0), x.size(1), x.size(2), x.size(3), B.size(2), B.size(3)};
  TORCH_CHECK(s.h % s.g == 0, "ssd_cpp: heads not divisible by groups");
  return s;
}

// Advance the P x N state of one head by one token; optionally write y_t.
template <typename T>
inline void ssd_step(T* H, T a, T dt, const T* x, const T* B, const T* C, T* y, int64_t P, int64_t N) {
  for (int64_t p = 0; p < P; ++p) {
    const T xp = dt * x[p];
    T* Hp = H + p * N;
    T acc = T(0);
#pragma omp simd reduction(+ : acc)
    for (int64_t n = 0; n < N; ++n) {
      const T hn = a * Hp[n] + xp * B[n];
      Hp[n] = hn;
      acc += hn * C[n];
    }
    if (y) y[p] = acc;
  }
}

// dst = one token's update of src, without the output contraction (the backward's recompute).
template <typename T>
inline void ssd_advance(const T* src, T* dst, T a, T dt, const T* x, const T* B, int64_t P, int64_t N) {
  for (int64_t p = 0; p < P; ++p) {
    const T xp = dt * x[p];
    const T* sp = src + p * N;
    T* dp = dst + p * N;
#pragma omp simd
    for (int64_t n = 0; n < N; ++n) dp[n] = a * sp[n] + xp * B[n];
  }
}

// Advance by two tokens in one sweep over the state (half the state traffic of two single
// steps); H1, if given, receives the state between the two tokens.
template <typename T>
inline void ssd_step2(T* H, T* H1, T a0, T d0, const T* x0, const T* B0, const T* C0, T* y0, T a1, T d1,
                      const T* x1, const T* B1, const T* C1, T* y1, int64_t P, int64_t N) {
  for (int64_t p = 0; p < P; ++p) {
    const T xp0 = d0 * x0[p], xp1 = d1 * x1[p];
    T* Hp = H + p * N;
    T* Hq = H1 ? H1 + p * N : nullptr;
    T acc0 = T(0), acc1 = T(0);
    if (Hq) {
#pragma omp simd reduction(+ : acc0, acc1)
      for (int64_t n = 0; n < N; ++n) {
        const T h0 = a0 * Hp[n] + xp0 * B0[n];
        Hq[n] = h0;
        acc0 += h0 * C0[n];
        const T h1 = a1 * h0 + xp1 * B1[n];
        Hp[n] = h1;
        acc1 += h1 * C1[n];
      }
    } else {
#pragma omp simd reduction(+ : acc0, acc1)
      for (int64_t n = 0; n < N; ++n) {
        const T h0 = a0 * Hp[n] + xp0 * B0[n];
        acc0 += h0 * C0[n];
        const T h1 = a1 * h0 + xp1 * B1[n];
        Hp[n] = h1;
        acc1 += h1 * C1[n];
      }
    }
    if (y0) y0[p] = acc0;
    if (y1) y1[p] = acc1;
  }
}

template <typename T>
void forward_impl(const torch::Tensor& x, const torch::Tensor& dt, const torch::Tensor& A, const torch::Tensor& B,
                  const torch::Tensor& C, torch::Tensor& y, T* ckpt, const Dims& s) {
  const T *px = x.data_ptr<T>(), *pdt = dt.data_ptr<T>(), *pA = A.data_ptr<T>();
  const T *pB = B.data_ptr<T>(), *pC = C.data_ptr<T>();
  T* py = y.data_ptr<T>();
  const int64_t PN = s.P * s.N, n_seg = (s.L + kSegment - 1) / kSegment;
  at::parallel_for(0, s.b * s.h, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> states((end - begin) * PN, T(0));
    // all heads of this thread advance through one tile before the next, so the tile's B/C rows
    // (shared by a group's heads) are reused from cache instead of re-read once per head
    for (int64_t t0 = 0; t0 < s.L; t0 += kTile) {
      const int64_t t1 = std::min(s.L, t0 + kTile);
      for (int64_t task = begin; task < end; ++task) {
        const int64_t bb = task / s.h, hh = task % s.h, gg = hh / s.per_group();
        T* H = states.data() + (task - begin) * PN;
        const auto xo = [&](int64_t t) { return ((bb * s.L + t) * s.h + hh) * s.P; };
        const auto bo = [&](int64_t t) { return ((bb * s.L + t) * s.g + gg) * s.N; };
        const auto dt_at = [&](int64_t t) { return pdt[(bb * s.L + t) * s.h + hh]; };
        int64_t t = t0;
        for (; t + 1 < t1; t += 2) {
          // kTile and kSegment are even, so a segment boundary never falls between the two tokens
          if (ckpt && t % kSegment == 0) std::copy(H, H + PN, ckpt + (task * n_seg + t / kSegment) * PN);
          const T d0 = dt_at(t), d1 = dt_at(t + 1);
          ssd_step2<T>(H, nullptr, std::exp(d0 * pA[hh]), d0, px + xo(t), pB + bo(t), pC + bo(t), py + xo(t),
                       std::exp(d1 * pA[hh]), d1, px + xo(t + 1), pB + bo(t + 1), pC + bo(t + 1), py + xo(t + 1),
                       s.P, s.N);
        }
        if (t < t1) {
          if (ckpt && t % kSegment == 0) std::copy(H, H + PN, ckpt + (task * n_seg + t / kSegment) * PN);
          const T d = dt_at(t);
          ssd_step<T>(H, std::exp(d * pA[hh]), d, px + xo(t), pB + bo(t), pC + bo(t), py + xo(t), s.P, s.N);
        }
      }
    }
  });
}

template <typename T>
void backward_impl(const torch::Tensor& x, const torch::Tensor& dt, const torch::Tensor& A, const torch::Tensor& B,
                   const torch::Tensor& C, const torch::Tensor& gy, torch::Tensor& gx, torch::Tensor& gdt,
                   torch::Tensor& gA_part, torch::Tensor& gB_part, torch::Tensor& gC_part, const torch::Tensor& ckpt,
                   const Dims& s, int64_t blocks) {
  const T* pck = ckpt.data_ptr<T>();
  const T *px = x.data_ptr<T>(), *pdt = dt.data_ptr<T>(), *pA = A.data_ptr<T>();
  const T *pB = B.data_ptr<T>(), *pC = C.data_ptr<T>(), *pgy = gy.data_ptr<T>();
  T *pgx = gx.data_ptr<T>(), *pgdt = gdt.data_ptr<T>(), *pgA = gA_part.data_ptr<T>();
  T *pgB = gB_part.data_ptr<T>(), *pgC = gC_part.data_ptr<T>();
  const int64_t per_group = s.per_group();
  const int64_t per_block = (per_group + blocks - 1) / blocks;
  const int64_t PN = s.P * s.N;
  const int64_t n_seg = (s.L + kSegment - 1) / kSegment;
  // task = (head block, batch, group): each task owns one slice of the partial B/C gradients
  at::parallel_for(0, blocks * s.b * s.g, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> seg((kSegment + 1) * PN), gH_all(per_block * PN);
    std::vector<double> gA_all(per_block);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t blk = task / (s.b * s.g), bb = (task / s.g) % s.b, gg = task % s.g;
      const int64_t h0 = gg * per_group + blk * per_block;
      const int64_t h1 = std::min(h0 + per_block, (gg + 1) * per_group);
      T* gBp = pgB + blk * s.b * s.L * s.g * s.N;
      T* gCp = pgC + blk * s.b * s.L * s.g * s.N;
      std::fill(gH_all.begin(), gH_all.end(), T(0));
      std::fill(gA_all.begin(), gA_all.end(), 0.0);
      // segments in reverse, every head of the block through one segment before the next so the
      // segment's B/C rows are reused from cache; seg[k] is the state before local step k
      // (seg[0] = the forward's checkpoint)
      for (int64_t sg = n_seg - 1; sg >= 0; --sg) {
        const int64_t t0 = sg * kSegment, t1 = std::min(s.L, t0 + kSegment);
        for (int64_t hh = h0; hh < h1; ++hh) {
          const T Ah = pA[hh];
          const T* ckpt_head = pck + (bb * s.h + hh) * n_seg * PN;
          T* gH = gH_all.data() + (hh - h0) * PN;  // dL/dh carried backwards, per head
          double& gA_acc = gA_all[hh - h0];
          std::copy(ckpt_head + sg * PN, ckpt_head + (sg + 1) * PN, seg.begin());
          for (int64_t t = t0; t < t1; ++t) {
            const int64_t tok = bb * s.L + t, k = t - t0;
            const T d = pdt[tok * s.h + hh];
            ssd_advance<T>(seg.data() + k * PN, seg.data() + (k + 1) * PN, std::exp(d * Ah), d,
                           px + (tok * s.h + hh) * s.P, pB + (tok * s.g + gg) * s.N, s.P, s.N);
          }
          for (int64_t t = t1 - 1; t >= t0; --t) {
            const int64_t tok = bb * s.L + t, k = t - t0;
            const T d = pdt[tok * s.h + hh];
            const T a = std::exp(d * Ah);
            const int64_t xo = (tok * s.h + hh) * s.P, bo = (tok * s.g + gg) * s.N;
            const T *xt = px + xo, *gyt = pgy + xo, *Bt = pB + bo, *Ct = pC + bo;
            const T *Hprev = seg.data() + k * PN, *Ht = seg.data() + (k + 1) * PN;
            T* gBt = gBp + bo;
            T* gCt = gCp + bo;
            T sum_w = T(0), sum_xb = T(0);
            for (int64_t p = 0; p < s.P; ++p) {
              const T gyp = gyt[p], xp = xt[p];
              T* gHp = gH + p * s.N;
              const T* Hp = Ht + p * s.N;
              const T* Hq = Hprev + p * s.N;
              T gxp = T(0), w = T(0);
#pragma omp simd reduction(+ : gxp, w)
              for (int64_t n = 0; n < s.N; ++n) {
                const T g = gHp[n] + gyp * Ct[n];  // dL/dh_t
                gHp[n] = a * g;                    // carried to step t-1
                gCt[n] += gyp * Hp[n];
                gBt[n] += g * d * xp;
                gxp += g * Bt[n];
                w += g * Hq[n];
              }
              pgx[xo + p] = d * gxp;
              sum_xb += xp * gxp;
              sum_w += w;
            }
            sum_w *= a;  // dL/d(dt_t A)
            pgdt[tok * s.h + hh] = sum_xb + sum_w * Ah;
            gA_acc += double(sum_w * d);
          }
        }
      }
      for (int64_t hh = h0; hh < h1; ++hh) pgA[bb * s.h + hh] = T(gA_all[hh - h0]);
    }
  });
}

std::vector<torch::Tensor> ssd_forward(torch::Tensor x, torch::Tensor dt, torch::Tensor A, torch::Tensor B,
                                       torch::Tensor C, bool keep_checkpoints) {
  const Dims s = dims_of(x, B);
  auto y = torch::empty_like(x);
  const int64_t n_seg = (s.L + kSegment - 1) / kSegment;
  // the state entering every kSegment-token segment, for the backward's recomputation
  auto ckpt = torch::empty({keep_checkpoints ? s.b * s.h * n_seg : 0, s.P, s.N}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssd_cpp_forward", [&] {
    forward_impl<scalar_t>(x, dt, A, B, C, y, keep_checkpoints ? ckpt.data_ptr<scalar_t>() : nullptr, s);
  });
  return {y, ckpt};
}

std::vector<torch::Tensor> ssd_backward(torch::Tensor x, torch::Tensor dt, torch::Tensor A, torch::Tensor B,
                                        torch::Tensor C, torch::Tensor gy, torch::Tensor ckpt) {
  const Dims s = dims_of(x, B);
  TORCH_CHECK(ckpt.size(0) == s.b * s.h * ((s.L + kSegment - 1) / kSegment), "ssd_cpp: checkpoints missing");
  const int64_t want = (2 * at::get_num_threads() + s.b * s.g - 1) / (s.b * s.g);
  const int64_t blocks = std::max<int64_t>(1, std::min<int64_t>(s.per_group(), want));
  auto gx = torch::empty_like(x);
  auto gdt = torch::empty_like(dt);
  auto gA_part = torch::empty({s.b, s.h}, x.options());
  auto gB_part = torch::zeros({blocks, s.b, s.L, s.g, s.N}, x.options());
  auto gC_part = torch::zeros({blocks, s.b, s.L, s.g, s.N}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssd_cpp_backward", [&] {
    backward_impl<scalar_t>(x, dt, A, B, C, gy, gx, gdt, gA_part, gB_part, gC_part, ckpt, s, blocks);
  });
  return {gx, gdt, gA_part.sum(0), gB_part.sum(0), gC_part.sum(0)};
}

}  // namespace

void register_ssd(pybind11::module& m) {
  m.def("ssd_forward", &ssd_forward, "SSD forward (CPU)");
  m.def("ssd_backward", &ssd_backward, "SSD backward (CPU)");
}
