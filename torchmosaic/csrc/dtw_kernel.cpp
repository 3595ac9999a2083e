// Soft-DTW / DTW CPU kernel for torchmosaic: pairs in SIMD lanes.
//
// A group of pairs (see FWD_LANES / BWD_LANES) is computed together; every DP cell is a
// short loop over the lanes with a compile-time trip count, so the compiler vectorises it
// (`#pragma omp simd`), exp and log included: in double they are inline C++ (exp_nonpositive,
// log_1_to_3) for the ranges the cells use, accurate to a few ulp (tests/test_dtw.py checks
// them through cell_math); float keeps glibc's libmvec, which measured faster there
// (INLINE_MATH_D / INLINE_MATH_F). The feature loop has a compile-time bound for D = 1..4 (generic
// fallback otherwise). Groups are formed from pairs sorted by length, so lanes do little
// padded work, and run in parallel with at::parallel_for.
//
// Built with -O3 -march=native -ffast-math -fno-associative-math (torchmosaic/_dtw_ext.py):
// the exp's round-to-nearest shift, (t + shift) - shift, must not be folded away.
// -ffast-math safety: no infinities are used. The DP boundary is a large finite sentinel
// (BIG); softmin(a, b, c) = m - g log(1 + exp((m - u)/g) + exp((m - v)/g)) with m the
// smallest and u, v the two others (2 exps per cell), so every exp argument is <= 0 and the
// log argument is in [1, 3]. Exp arguments are also clamped from below (Lanes::exp_floor).
// The backward pass uses the forward's softmin probabilities (no exp of its own).
//
// Layouts: X (Bx, N, D), Y (By, M, D) contiguous; pair p compares X[ix[p], :xl[ix[p]]] with
// Y[iy[p], :yl[iy[p]]]. Band: Sakoe-Chiba radius r >= 0 with tslearn's convention
// (min(0, m-n) - r <= j - i <= max(0, m-n) + r), r < 0 for none.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <type_traits>
#include <vector>

#ifndef EXP_FLOOR_D
#define EXP_FLOOR_D -60.0
#endif
// Lanes per group (pairs computed together; -D overrides each). A forward row is a
// dependency chain (cell j needs cell j-1), so a group runs several independent registers
// per cell. Measured on this project's machines:
// * AVX-512 (Intel, with libmvec's exp/log, before the inline exp/log below): 32 pairs per
//   forward (16 was 2-5x slower, 64 2x slower), one register (8 / 16) for the backward. Not
//   re-measured with the inline exp/log.
// * otherwise (tuned on AMD Zen 3, AVX2, one thread, 40 series of 150-250 samples, CPU
//   time on a loaded machine; double with the inline exp/log): double: 8 pairs per
//   forward, with or without path length (16 and 32 were 4-70 % slower, 4 was 1.6x slower),
//   4 for the backward (8 and 16 were 9-15 % slower); float (libmvec's exp/log): 16 per
//   forward (32 was 2.3x slower), 8 for the backward (16: 2 % slower).
#if defined(__AVX512F__)
#define TM_LANES_FWD_D 32
#define TM_LANES_FWD_F 32
#define TM_LANES_BWD_D 8
#define TM_LANES_BWD_F 16
#else
#define TM_LANES_FWD_D 8
#define TM_LANES_FWD_F 16
#define TM_LANES_BWD_D 4
#define TM_LANES_BWD_F 8
#endif
// Which exp/log the cells use: the inline ones below (1) or libmvec's (0). Measured on
// AMD Zen 3 (AVX2, one thread): double's default path (divergence with path lengths) 1.5x
// faster inline, its backward 8 % slower; float 16 % (forward) and 11 % (backward) slower
// inline, so float keeps libmvec.
#ifndef INLINE_MATH_D
#define INLINE_MATH_D 1
#endif
#ifndef INLINE_MATH_F
#define INLINE_MATH_F 0
#endif
#ifndef FWD_LANES_D
#define FWD_LANES_D TM_LANES_FWD_D
#endif
#ifndef FWD_LANES_F
#define FWD_LANES_F TM_LANES_FWD_F
#endif
#ifndef LEN_LANES_D
#define LEN_LANES_D TM_LANES_FWD_D
#endif
#ifndef LEN_LANES_F
#define LEN_LANES_F TM_LANES_FWD_F
#endif
#ifndef BWD_LANES_D
#define BWD_LANES_D TM_LANES_BWD_D
#endif
#ifndef BWD_LANES_F
#define BWD_LANES_F TM_LANES_BWD_F
#endif

namespace {

template <typename S> struct Lanes;
// big: finite stand-in for +inf. exp_floor: exp arguments are clamped from below here, where
// exp() is below the type's rounding next to 1 (e^-60 ~ 1e-26, e^-30 ~ 1e-13), so values
// are unchanged at working precision and exp_nonpositive's 2^k stays a normal number.
template <> struct Lanes<double> {
  static constexpr int fwd = FWD_LANES_D;
  static constexpr int len = LEN_LANES_D;
  static constexpr int bwd = BWD_LANES_D;
  static constexpr double big = 1e300;
  static constexpr double exp_floor = EXP_FLOOR_D;
  static constexpr bool inline_math = INLINE_MATH_D;
};
template <> struct Lanes<float> {
  static constexpr int fwd = FWD_LANES_F;
  static constexpr int len = LEN_LANES_F;
  static constexpr int bwd = BWD_LANES_F;
  static constexpr float big = 1e30f;
  static constexpr float exp_floor = -30.0f;
  static constexpr bool inline_math = INLINE_MATH_F;
};

// Inline exp and log for the ranges the cells use, in plain C++ (no intrinsics) so that they
// vectorise inside the `#pragma omp simd` loops for any -march; they replace libmvec's
// vector exp/log calls (one call per cell, which spilled the registers of the other lanes).
// Bit manipulation goes through memcpy to an unsigned integer of the same width, which the
// vectoriser turns into register moves.
template <typename S> struct Uint;
template <> struct Uint<double> { using type = uint64_t; static constexpr int mant = 52, bias = 1023; };
template <> struct Uint<float> { using type = uint32_t; static constexpr int mant = 23, bias = 127; };

template <typename To, typename From>
__attribute__((always_inline)) inline To bits_as(From v) {
  static_assert(sizeof(To) == sizeof(From), "same width");
  To out;
  std::memcpy(&out, &v, sizeof(To));
  return out;
}

// exp(x) for x in [Lanes<S>::exp_floor, 0]: x = k ln2 + r with k = round(x / ln2) (the
// 1.5 * 2^mant shift rounds to nearest and leaves k + bias in the low bits), |r| <= ln2 / 2,
// exp(r) by its Taylor polynomial (degree 13 for double, 7 for float: truncation below
// 1e-17 and 5e-9 relative), and 2^k put into the exponent bits. No range checks: the
// callers clamp x to [exp_floor, 0], where 2^k stays a normal number. The shifted value is
// rounded on its own (the kernel is built with -fno-associative-math, else (t + c) - c
// would fold to t). Estrin's scheme keeps the dependency chain short (the recursion is
// latency-bound along a row).
template <typename S>
__attribute__((always_inline)) inline S exp_nonpositive(S x) {
  using U = typename Uint<S>::type;
  constexpr S log2e = (S)1.4426950408889634074;
  constexpr S ln2_hi = std::is_same<S, double>::value ? (S)6.93147180369123816490e-01
                                                      : (S)0.693145751953125f;
  constexpr S ln2_lo = std::is_same<S, double>::value ? (S)1.90821492927058770002e-10
                                                      : (S)1.428606765330187045e-06f;
  constexpr S shift = (S)(3LL << (Uint<S>::mant - 1));  // 1.5 * 2^mant
  const S t = x * log2e + shift;
  const S k = t - shift;
  const S r = (x - k * ln2_hi) - k * ln2_lo;
  const S r2 = r * r, r4 = r2 * r2;
  S p;
  if (std::is_same<S, double>::value) {
    const S r8 = r4 * r4;
    const S c01 = (S)1 + r, c23 = (S)(1.0 / 2) + r * (S)(1.0 / 6);
    const S c45 = (S)(1.0 / 24) + r * (S)(1.0 / 120);
    const S c67 = (S)(1.0 / 720) + r * (S)(1.0 / 5040);
    const S c89 = (S)(1.0 / 40320) + r * (S)(1.0 / 362880);
    const S c1011 = (S)(1.0 / 3628800) + r * (S)(1.0 / 39916800);
    const S c1213 = (S)(1.0 / 479001600) + r * (S)(1.0 / 6227020800.0);
    const S c0_3 = c01 + r2 * c23, c4_7 = c45 + r2 * c67, c8_11 = c89 + r2 * c1011;
    p = (c0_3 + r4 * c4_7) + r8 * (c8_11 + r4 * c1213);
  } else {
    const S c01 = (S)1 + r, c23 = (S)(1.0 / 2) + r * (S)(1.0 / 6);
    const S c45 = (S)(1.0 / 24) + r * (S)(1.0 / 120);
    const S c67 = (S)(1.0 / 720) + r * (S)(1.0 / 5040);
    p = (c01 + r2 * c23) + r4 * (c45 + r2 * c67);
  }
  const U scale_bits = (bits_as<U>(t) + (U)Uint<S>::bias) << Uint<S>::mant;
  return p * bits_as<S>(scale_bits);
}

// log(x) for x in [1, 3] (the softmin's 1 + exp + exp): x = 2^k m with k in {0, 1, 2}
// chosen by compares (no integer conversion) so that m is in [sqrt(2)/2, sqrt(2)), then
// fdlibm's log(1 + f) = f - f^2/2 + s (f^2/2 + R(s^2)), s = f / (2 + f), with its minimax
// R (error below 2^-58 for double; musl's logf coefficients for float). inv_x returns 1/x,
// taken from the same division as s.
template <typename S>
__attribute__((always_inline)) inline S log_1_to_3(S x, S& inv_x) {
  constexpr S sqrt2 = (S)1.41421356237309504880;
  constexpr S ln2_hi = std::is_same<S, double>::value ? (S)6.93147180369123816490e-01
                                                      : (S)6.9313812256e-01f;
  constexpr S ln2_lo = std::is_same<S, double>::value ? (S)1.90821492927058770002e-10
                                                      : (S)9.0580006145e-06f;
  const bool ge1 = x >= sqrt2, ge2 = x >= (S)2 * sqrt2;
  const S k = (ge1 ? (S)1 : (S)0) + (ge2 ? (S)1 : (S)0);
  const S m = x * (ge2 ? (S)0.25 : (ge1 ? (S)0.5 : (S)1));
  const S f = m - (S)1;
  // one division for s = f / (2 + f) and 1 / x: r = 1 / ((2 + f) x)
  const S two_f = (S)2 + f;
  const S r = (S)1 / (two_f * x);
  inv_x = two_f * r;
  const S s = f * x * r;
  const S hfsq = (S)0.5 * f * f;
  const S z = s * s, w = z * z;
  S R;
  if (std::is_same<S, double>::value) {
    const S t1 = w * ((S)3.999999999940941908e-01 +
                      w * ((S)2.222219843214978396e-01 + w * (S)1.531383769920937332e-01));
    const S t2 = z * ((S)6.666666666666735130e-01 +
                      w * ((S)2.857142874366239149e-01 +
                           w * ((S)1.818357216161805012e-01 + w * (S)1.479819860511658591e-01)));
    R = t2 + t1;
  } else {
    const S t1 = w * ((S)0.40000972152f + w * (S)0.24279078841f);
    const S t2 = z * ((S)0.66666662693f + w * (S)0.28498786688f);
    R = t2 + t1;
  }
  return s * (hfsq + R) + k * ln2_lo - hfsq + f + k * ln2_hi;
}

// The cells' exp (x in [exp_floor, 0]) and log (x in [1, 3], with 1/x): inline or libmvec's
// (vectorised by -ffast-math), as Lanes<S>::inline_math says.
template <typename S>
__attribute__((always_inline)) inline S cell_exp(S x) {
  return Lanes<S>::inline_math ? exp_nonpositive(x) : std::exp(x);
}
template <typename S>
__attribute__((always_inline)) inline S cell_log(S x, S& inv_x) {
  if (Lanes<S>::inline_math) return log_1_to_3(x, inv_x);
  inv_x = (S)1 / x;
  return std::log(x);
}

struct Pair {
  int64_t p, x, y, n, m;
};

// Sort pairs by (n bucket, m) so each group of lanes has similar lengths.
std::vector<Pair> make_pairs(const torch::Tensor& xl, const torch::Tensor& yl,
                             const torch::Tensor& ix, const torch::Tensor& iy) {
  auto xla = xl.accessor<int64_t, 1>();
  auto yla = yl.accessor<int64_t, 1>();
  auto ixa = ix.accessor<int64_t, 1>();
  auto iya = iy.accessor<int64_t, 1>();
  const int64_t P = ix.size(0);
  std::vector<Pair> pairs(P);
  for (int64_t p = 0; p < P; ++p) {
    pairs[p] = {p, ixa[p], iya[p], xla[ixa[p]], yla[iya[p]]};
  }
  std::sort(pairs.begin(), pairs.end(), [](const Pair& a, const Pair& b) {
    const int64_t ka = a.n / 8, kb = b.n / 8;
    if (ka != kb) return ka < kb;
    if (a.m != b.m) return a.m < b.m;
    return a.n < b.n;
  });
  return pairs;
}

template <typename S, int L>
struct Group {
  int count = 0;            // real pairs in this group (<= L)
  int64_t nmax = 0, mmax = 0;
  int64_t n[L], m[L], pid[L];
  S ns[L], ms[L];            // lengths as S, for vector compares
  S lo[L], hi[L];           // band limits on j - i, per lane
  std::vector<S> xp, yp;    // packed series: [i][d][lane]
};

template <typename S, int L>
void pack(Group<S, L>& g, const std::vector<Pair>& pairs, int64_t start, int64_t P,
          const S* X, const S* Y, int64_t N, int64_t M, int64_t D, int64_t band) {
  g.count = (int)std::min<int64_t>(L, P - start);
  g.nmax = 0;
  g.mmax = 0;
  for (int l = 0; l < L; ++l) {
    if (l < g.count) {
      const Pair& q = pairs[start + l];
      g.n[l] = q.n; g.m[l] = q.m; g.pid[l] = q.p;
      g.ns[l] = (S)q.n; g.ms[l] = (S)q.m;
      g.nmax = std::max(g.nmax, q.n);
      g.mmax = std::max(g.mmax, q.m);
      if (band >= 0) {
        const int64_t delta = q.m - q.n;
        g.lo[l] = (S)(std::min<int64_t>(0, delta) - band);
        g.hi[l] = (S)(std::max<int64_t>(0, delta) + band);
      } else {
        g.lo[l] = (S)-1e9; g.hi[l] = (S)1e9;
      }
    } else {
      g.n[l] = -1; g.m[l] = -1; g.pid[l] = -1;
      g.ns[l] = (S)-1; g.ms[l] = (S)-1;
      g.lo[l] = (S)-1e9; g.hi[l] = (S)1e9;
    }
  }
  g.xp.assign((size_t)g.nmax * D * L, (S)0);
  g.yp.assign((size_t)g.mmax * D * L, (S)0);
  for (int l = 0; l < g.count; ++l) {
    const Pair& q = pairs[start + l];
    const S* xs = X + q.x * N * D;
    const S* ys = Y + q.y * M * D;
    for (int64_t i = 0; i < q.n; ++i)
      for (int64_t d = 0; d < D; ++d) g.xp[(i * D + d) * L + l] = xs[i * D + d];
    for (int64_t j = 0; j < q.m; ++j)
      for (int64_t d = 0; d < D; ++d) g.yp[(j * D + d) * L + l] = ys[j * D + d];
  }
}

// cost[l] = ||x_i - y_j||^2 for every lane; DC > 0 is a compile-time feature count.
template <typename S, int L, int DC>
__attribute__((always_inline)) inline void lane_cost(S* __restrict cost, const S* __restrict xi, const S* __restrict yj,
                      int64_t Drt) {
  constexpr bool fixed = DC > 0;
  const int64_t D = fixed ? DC : Drt;
#pragma omp simd
  for (int l = 0; l < L; ++l) cost[l] = 0;
  for (int64_t d = 0; d < D; ++d) {
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      const S t = xi[d * L + l] - yj[d * L + l];
      cost[l] += t * t;
    }
  }
}

// One DP cell for all lanes: out = softmin(diag, up, left) + cost, BIG outside the band.
// The pointers never overlap (distinct cells), which __restrict tells the vectoriser.
template <typename S, int L>
__attribute__((always_inline)) inline void soft_cell(const S* __restrict pd, const S* __restrict pu, const S* __restrict pl,
                      const S* __restrict cost, const S* __restrict lo,
                      const S* __restrict hi, S off, S gamma, S inv_g, S* __restrict out) {
  constexpr S BIG = Lanes<S>::big;
  constexpr S FLOOR = Lanes<S>::exp_floor;
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    const S a = pd[l], b = pu[l], c = pl[l];
    const S m1 = std::min(a, b), M1 = std::max(a, b);
    const S mn = std::min(m1, c), u = std::max(m1, c);
    const S tot = (S)1 + cell_exp(std::max(FLOOR, (mn - u) * inv_g)) +
                  cell_exp(std::max(FLOOR, (mn - M1) * inv_g));
    S inv_tot;
    const S v = mn - gamma * cell_log(tot, inv_tot) + cost[l];
    const bool in = (off >= lo[l]) & (off <= hi[l]);
    out[l] = in ? std::min(v, BIG) : BIG;
  }
}

// As soft_cell, plus the soft path length P = 1 + sum_pred p_pred P_pred.
template <typename S, int L>
__attribute__((always_inline)) inline void soft_cell_len(const S* __restrict pd, const S* __restrict pu,
                          const S* __restrict pl, const S* __restrict cost,
                          const S* __restrict lo, const S* __restrict hi, S off, S gamma,
                          S inv_g, S* __restrict out, const S* __restrict ld,
                          const S* __restrict lu, const S* __restrict ll,
                          S* __restrict lout) {
  constexpr S BIG = Lanes<S>::big;
  constexpr S FLOOR = Lanes<S>::exp_floor;
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    const S a = pd[l], b = pu[l], c = pl[l];
    const bool ab = a <= b;
    const S m1 = ab ? a : b, M1 = ab ? b : a;
    const S lm1 = ab ? ld[l] : lu[l], lM1 = ab ? lu[l] : ld[l];
    const bool cm = c < m1;
    const S mn = cm ? c : m1, u = cm ? m1 : c;
    const S lmn = cm ? ll[l] : lm1, lu2 = cm ? lm1 : ll[l];
    const S eu = cell_exp(std::max(FLOOR, (mn - u) * inv_g));
    const S ev = cell_exp(std::max(FLOOR, (mn - M1) * inv_g));
    const S tot = (S)1 + eu + ev;
    S inv_tot;
    const S v = mn - gamma * cell_log(tot, inv_tot) + cost[l];
    const bool in = (off >= lo[l]) & (off <= hi[l]);
    out[l] = in ? std::min(v, BIG) : BIG;
    lout[l] = (S)1 + (lmn + eu * lu2 + ev * lM1) * inv_tot;
  }
}

// Forward soft-DTW over one group, rows i = 1..nmax, keeping two rows of R. With LEN the
// soft path length recursion P = 1 + sum p_pred P_pred runs alongside.
template <typename S, int L, int DC, bool LEN>
void soft_group(const Group<S, L>& g, S gamma, int64_t D, S* out_val, S* out_len) {
  constexpr S BIG = Lanes<S>::big;
  const int64_t W = g.mmax + 1;
  std::vector<S> rows((size_t)2 * W * L);
  S* R0 = rows.data();
  S* R1 = rows.data() + W * L;
  std::vector<S> prow, pcur;
  if (LEN) { prow.assign(W * L, (S)0); pcur.assign(W * L, (S)0); }
  for (int l = 0; l < L; ++l) R0[l] = 0;
  for (int64_t j = 1; j < W; ++j)
    for (int l = 0; l < L; ++l) R0[j * L + l] = BIG;
  const S inv_g = (S)1 / gamma;
  alignas(64) S cost[L];
  for (int64_t i = 1; i <= g.nmax; ++i) {
    S* prev = (i & 1) ? R0 : R1;
    S* cur = (i & 1) ? R1 : R0;
    for (int l = 0; l < L; ++l) cur[l] = BIG;
    const S* xi = g.xp.data() + (i - 1) * D * L;
    for (int64_t j = 1; j < W; ++j) {
      lane_cost<S, L, DC>(cost, xi, g.yp.data() + (j - 1) * D * L, D);
      const S off = (S)(j - i);
      if (LEN) {
        soft_cell_len<S, L>(prev + (j - 1) * L, prev + j * L, cur + (j - 1) * L, cost, g.lo,
                            g.hi, off, gamma, inv_g, cur + j * L, prow.data() + (j - 1) * L,
                            prow.data() + j * L, pcur.data() + (j - 1) * L,
                            pcur.data() + j * L);
      } else {
        soft_cell<S, L>(prev + (j - 1) * L, prev + j * L, cur + (j - 1) * L, cost, g.lo, g.hi,
                        off, gamma, inv_g, cur + j * L);
      }
    }
    for (int l = 0; l < g.count; ++l) {
      if (g.n[l] == i) {
        out_val[l] = cur[g.m[l] * L + l];
        if (LEN) out_len[l] = pcur[g.m[l] * L + l];
      }
    }
    if (LEN) std::swap(prow, pcur);
  }
}

// Exact DTW cell for all lanes, with the optimal path length. Ties: diagonal, then up
// (i-1, j), then left (i, j-1), as tslearn's backtracking.
template <typename S, int L>
__attribute__((always_inline)) inline void hard_cell(const S* __restrict pd, const S* __restrict pu, const S* __restrict pl,
                      const S* __restrict cost, const S* __restrict lo,
                      const S* __restrict hi, S off, S* __restrict out,
                      const S* __restrict ld, const S* __restrict lu, const S* __restrict ll,
                      S* __restrict lout) {
  constexpr S BIG = Lanes<S>::big;
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    const S a = pd[l], b = pu[l], c = pl[l];
    const bool ab = a <= b;
    const S m1 = ab ? a : b;
    const S lm1 = ab ? ld[l] : lu[l];
    const bool cm = c < m1;
    const S mn = cm ? c : m1;
    const S v = mn + cost[l];
    const bool in = (off >= lo[l]) & (off <= hi[l]);
    out[l] = in ? std::min(v, BIG) : BIG;
    lout[l] = (cm ? ll[l] : lm1) + (S)1;
  }
}

template <typename S, int L, int DC>
void hard_group(const Group<S, L>& g, int64_t D, S* out_val, S* out_len) {
  constexpr S BIG = Lanes<S>::big;
  const int64_t W = g.mmax + 1;
  std::vector<S> prev(W * L), cur(W * L), lprev(W * L, (S)0), lcur(W * L, (S)0);
  for (int l = 0; l < L; ++l) prev[l] = 0;
  for (int64_t j = 1; j < W; ++j)
    for (int l = 0; l < L; ++l) prev[j * L + l] = BIG;
  alignas(64) S cost[L];
  for (int64_t i = 1; i <= g.nmax; ++i) {
    for (int l = 0; l < L; ++l) cur[l] = BIG;
    const S* xi = g.xp.data() + (i - 1) * D * L;
    for (int64_t j = 1; j < W; ++j) {
      lane_cost<S, L, DC>(cost, xi, g.yp.data() + (j - 1) * D * L, D);
      hard_cell<S, L>(prev.data() + (j - 1) * L, prev.data() + j * L, cur.data() + (j - 1) * L,
                      cost, g.lo, g.hi, (S)(j - i), cur.data() + j * L,
                      lprev.data() + (j - 1) * L, lprev.data() + j * L,
                      lcur.data() + (j - 1) * L, lcur.data() + j * L);
    }
    for (int l = 0; l < g.count; ++l) {
      if (g.n[l] == i) {
        out_val[l] = cur[g.m[l] * L + l];
        out_len[l] = lcur[g.m[l] * L + l];
      }
    }
    std::swap(prev, cur);
    std::swap(lprev, lcur);
  }
}

// Forward cell that also stores the softmin probabilities of the diagonal and upper
// predecessors (the left one is 1 - both): pd_out, pu_out. Branch-free mapping of the sorted
// (min, u, M1) exps back to (diag, up, left).
template <typename S, int L>
__attribute__((always_inline)) inline void soft_cell_prob(
    const S* __restrict pd, const S* __restrict pu, const S* __restrict pl,
    const S* __restrict cost, const S* __restrict lo, const S* __restrict hi, S off, S gamma,
    S inv_g, S* __restrict out, S* __restrict pd_out, S* __restrict pu_out) {
  constexpr S BIG = Lanes<S>::big;
  constexpr S FLOOR = Lanes<S>::exp_floor;
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    const S a = pd[l], b = pu[l], c = pl[l];
    const bool ab = a <= b;
    const S m1 = ab ? a : b, M1 = ab ? b : a;
    const bool cm = c < m1;
    const S mn = cm ? c : m1, u = cm ? m1 : c;
    const S eu = cell_exp(std::max(FLOOR, (mn - u) * inv_g));
    const S ev = cell_exp(std::max(FLOOR, (mn - M1) * inv_g));
    const S tot = (S)1 + eu + ev;
    S inv_tot;
    const S v = mn - gamma * cell_log(tot, inv_tot) + cost[l];
    const bool in = (off >= lo[l]) & (off <= hi[l]);
    out[l] = in ? std::min(v, BIG) : BIG;
    const S w_m1 = cm ? eu : (S)1;  // weight of the smaller of (diag, up)
    pd_out[l] = (ab ? w_m1 : ev) * inv_tot;
    pu_out[l] = (ab ? ev : w_m1) * inv_tot;
  }
}

// Backward cell for all lanes: E(i, j) = E(i+1, j) p_up(i+1, j) + E(i, j+1) p_left(i, j+1)
// + E(i+1, j+1) p_diag(i+1, j+1), with the probabilities stored by the forward pass; 0
// outside the lane's lengths and band, 1 at its end cell.
template <typename S, int L>
__attribute__((always_inline)) inline void back_cell(
    const S* __restrict ed, const S* __restrict pu_d, const S* __restrict er,
    const S* __restrict pd_r, const S* __restrict pu_r, const S* __restrict eg,
    const S* __restrict pd_g, const Group<S, L>& g, S si, S sj, S* __restrict ec) {
  const S off = sj - si;
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    S e = ed[l] * pu_d[l] + er[l] * ((S)1 - pd_r[l] - pu_r[l]) + eg[l] * pd_g[l];
    const bool inside = (si <= g.ns[l]) & (sj <= g.ms[l]) & (off >= g.lo[l]) & (off <= g.hi[l]);
    const bool end = (si == g.ns[l]) & (sj == g.ms[l]);
    e = end ? (S)1 : (inside ? e : (S)0);
    ec[l] = e;
  }
}

// gacc += 2 gout E(i, j) (x_i - y_j) (the row's d/dx_i, kept in registers), d/dy_j -= the
// same, for all lanes; DC > 0 is the compile-time feature count.
template <typename S, int L, int DC>
__attribute__((always_inline)) inline void grad_cell(
    const S* __restrict ec, const S* __restrict go, const S* __restrict xi,
    const S* __restrict yj, S* __restrict gacc, S* __restrict gyj, int64_t Drt) {
  const int64_t D = DC > 0 ? DC : Drt;
  for (int64_t d = 0; d < D; ++d) {
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      const S t = ec[l] * go[l] * (xi[d * L + l] - yj[d * L + l]);
      gacc[d * L + l] += t;
      gyj[d * L + l] -= t;
    }
  }
}

// Forward rows r0+1..r1 of one group from row r0 (in rows[r0 % 3]), two rows at a time in a
// skewed wavefront: cell (i+1, j-1) does not depend on cell (i, j), so the two dependency
// chains along j overlap (the recursion is latency-bound). With PROB the softmin
// probabilities of row i go to pdt/put row (i - r0 - 1). on_row(i, row) sees each finished
// row; the three row buffers rotate (row i lives in rows[i % 3]).
template <typename S, int L, int DC, bool PROB, typename F>
void sweep_rows(const Group<S, L>& g, S gamma, int64_t D, int64_t r0, int64_t r1,
                S* const rows[3], S* pdt, S* put, F&& on_row) {
  constexpr S BIG = Lanes<S>::big;
  const int64_t W = g.mmax + 2;
  const int64_t rowsz = W * L;
  const S inv_g = (S)1 / gamma;
  alignas(64) S c1[L];
  alignas(64) S c2[L];
  auto cell = [&](int64_t i, int64_t j, const S* prev, const S* cur_left, S* out, S* cost) {
    lane_cost<S, L, DC>(cost, g.xp.data() + (i - 1) * D * L, g.yp.data() + (j - 1) * D * L, D);
    if (PROB) {
      S* pdi = pdt + (i - r0 - 1) * rowsz;
      S* pui = put + (i - r0 - 1) * rowsz;
      soft_cell_prob<S, L>(prev + (j - 1) * L, prev + j * L, cur_left, cost, g.lo, g.hi,
                           (S)(j - i), gamma, inv_g, out, pdi + j * L, pui + j * L);
    } else {
      soft_cell<S, L>(prev + (j - 1) * L, prev + j * L, cur_left, cost, g.lo, g.hi,
                      (S)(j - i), gamma, inv_g, out);
    }
  };
  auto finish = [&](int64_t i) {
    S* row = rows[i % 3];
    for (int l = 0; l < L; ++l) row[(W - 1) * L + l] = BIG;
    if (PROB) {
      S* pdi = pdt + (i - r0 - 1) * rowsz;
      S* pui = put + (i - r0 - 1) * rowsz;
      for (int l = 0; l < L; ++l) { pdi[(W - 1) * L + l] = 0; pui[(W - 1) * L + l] = 0; }
    }
    on_row(i, row);
  };
  const int64_t m = g.mmax;
  int64_t i = r0 + 1;
  for (; i + 1 <= r1; i += 2) {
    const S* A = rows[(i - 1) % 3];
    S* B = rows[i % 3];
    S* C = rows[(i + 1) % 3];
    for (int l = 0; l < L; ++l) { B[l] = BIG; C[l] = BIG; }
    cell(i, 1, A, B, B + L, c1);
    for (int64_t j = 2; j <= m; ++j) {
      cell(i, j, A, B + (j - 1) * L, B + j * L, c1);
      cell(i + 1, j - 1, B, C + (j - 2) * L, C + (j - 1) * L, c2);
    }
    cell(i + 1, m, B, C + (m - 1) * L, C + m * L, c2);
    finish(i);
    finish(i + 1);
  }
  if (i == r1) {
    const S* A = rows[(i - 1) % 3];
    S* B = rows[i % 3];
    for (int l = 0; l < L; ++l) B[l] = BIG;
    for (int64_t j = 1; j <= m; ++j) cell(i, j, A, B + (j - 1) * L, B + j * L, c1);
    finish(i);
  }
}

// Backward for one group (Cuturi & Blondel 2017, Algorithm 2, in probability form).
// Pass 1 runs the forward recursion and keeps every K-th row of R (checkpoints). Pass 2 walks
// the blocks of K rows from the bottom up: it recomputes the block's rows from its checkpoint,
// storing the softmin probabilities of the diagonal and upper predecessors (a table small
// enough to stay in L2), then runs the expected-alignment recursion over the block (no exp)
// and accumulates the gradients into packed [i][d][lane] buffers.
template <typename S, int L, int DC>
void soft_backward_group(const Group<S, L>& g, S gamma, int64_t D, const S* gout,
                         std::vector<S>& gxp, std::vector<S>& gyp) {
  constexpr S BIG = Lanes<S>::big;
  const int64_t W = g.mmax + 2;
  const int64_t rowsz = W * L;
  const int64_t K = std::max<int64_t>(
      2, (int64_t)(384 * 1024) / (int64_t)(2 * rowsz * sizeof(S)));
  const int64_t nblocks = (g.nmax + K - 1) / K;
  thread_local std::vector<S> ckpt, rows, pdt, put, pd_below, pu_below, e_next, e_cur;
  ckpt.resize((size_t)nblocks * rowsz);
  pdt.resize((size_t)K * rowsz);
  put.resize((size_t)K * rowsz);

  // pass 1: forward, checkpointing rows 0, K, 2K, ...
  rows.resize((size_t)3 * rowsz);
  S* const rbuf[3] = {rows.data(), rows.data() + rowsz, rows.data() + 2 * rowsz};
  S* R0 = rbuf[0];
  for (int l = 0; l < L; ++l) R0[l] = 0;
  for (int64_t j = 1; j < W; ++j)
    for (int l = 0; l < L; ++l) R0[j * L + l] = BIG;
  std::copy(R0, R0 + rowsz, ckpt.begin());
  sweep_rows<S, L, DC, false>(g, gamma, D, 0, g.nmax, rbuf, nullptr, nullptr,
                              [&](int64_t i, const S* row) {
                                if (i % K == 0 && i / K < nblocks)
                                  std::copy(row, row + rowsz, ckpt.begin() + (i / K) * rowsz);
                              });

  // pass 2: blocks from the bottom up
  pd_below.assign((size_t)rowsz, (S)0);  // probabilities of the row below the block
  pu_below.assign((size_t)rowsz, (S)0);
  e_next.assign((size_t)rowsz, (S)0);
  e_cur.assign((size_t)rowsz, (S)0);
  gxp.assign((size_t)g.nmax * D * L, (S)0);
  gyp.assign((size_t)g.mmax * D * L, (S)0);
  alignas(64) S go[L];
  for (int l = 0; l < L; ++l) go[l] = l < g.count ? (S)2 * gout[l] : (S)0;
  for (int64_t b = nblocks - 1; b >= 0; --b) {
    const int64_t r0 = b * K, r1 = std::min(g.nmax, r0 + K);
    std::copy(ckpt.begin() + b * rowsz, ckpt.begin() + (b + 1) * rowsz, rbuf[r0 % 3]);
    sweep_rows<S, L, DC, true>(g, gamma, D, r0, r1, rbuf, pdt.data(), put.data(),
                               [](int64_t, const S*) {});
    for (int64_t i = r1; i > r0; --i) {
      const S* xi = g.xp.data() + (i - 1) * D * L;
      S* gxi = gxp.data() + (i - 1) * D * L;
      const S* pdi = pdt.data() + (i - r0 - 1) * rowsz;
      const S* pui = put.data() + (i - r0 - 1) * rowsz;
      const S* pdn = i == r1 ? pd_below.data() : pdt.data() + (i - r0) * rowsz;
      const S* pun = i == r1 ? pu_below.data() : put.data() + (i - r0) * rowsz;
      for (int l = 0; l < L; ++l) e_cur[(W - 1) * L + l] = 0;
      alignas(64) S gacc[(DC > 0 ? DC : 1) * L];
      S* acc = DC > 0 ? gacc : gxi;  // runtime D: accumulate in place
      if (DC > 0)
        for (int k = 0; k < (DC > 0 ? DC : 1) * L; ++k) gacc[k] = 0;
      for (int64_t j = g.mmax; j >= 1; --j) {
        S* ec = e_cur.data() + j * L;
        back_cell<S, L>(e_next.data() + j * L, pun + j * L, e_cur.data() + (j + 1) * L,
                        pdi + (j + 1) * L, pui + (j + 1) * L, e_next.data() + (j + 1) * L,
                        pdn + (j + 1) * L, g, (S)i, (S)j, ec);
        grad_cell<S, L, DC>(ec, go, xi, g.yp.data() + (j - 1) * D * L, acc,
                            gyp.data() + (j - 1) * D * L, D);
      }
      if (DC > 0)
        for (int k = 0; k < (DC > 0 ? DC : 1) * L; ++k) gxi[k] = gacc[k];
      std::swap(e_next, e_cur);
    }
    std::copy(pdt.begin(), pdt.begin() + rowsz, pd_below.begin());
    std::copy(put.begin(), put.begin() + rowsz, pu_below.begin());
  }
}

template <typename S, int L, typename F>
void for_groups(const std::vector<Pair>& pairs, F&& fn) {
  const int64_t P = (int64_t)pairs.size();
  const int64_t ng = (P + L - 1) / L;
  at::parallel_for(0, ng, 1, [&](int64_t b, int64_t e) {
    for (int64_t k = b; k < e; ++k) fn(k * L);
  });
}

void check_inputs(const torch::Tensor& X, const torch::Tensor& Y, const torch::Tensor& xl,
                  const torch::Tensor& yl, const torch::Tensor& ix, const torch::Tensor& iy) {
  TORCH_CHECK(X.device().is_cpu() && Y.device().is_cpu(), "CPU tensors expected");
  TORCH_CHECK(X.dim() == 3 && Y.dim() == 3 && X.size(2) == Y.size(2), "bad shapes");
  TORCH_CHECK(X.is_contiguous() && Y.is_contiguous(), "contiguous tensors expected");
  TORCH_CHECK(X.scalar_type() == Y.scalar_type(), "dtype mismatch");
  TORCH_CHECK(xl.scalar_type() == torch::kLong && yl.scalar_type() == torch::kLong &&
                  ix.scalar_type() == torch::kLong && iy.scalar_type() == torch::kLong,
              "int64 lengths and indices expected");
  TORCH_CHECK(ix.size(0) == iy.size(0), "ix and iy differ in size");
}

#define DISPATCH_D(D, NAME, ...)                        \
  switch (D) {                                          \
    case 1: { constexpr int NAME = 1; __VA_ARGS__; break; } \
    case 2: { constexpr int NAME = 2; __VA_ARGS__; break; } \
    case 3: { constexpr int NAME = 3; __VA_ARGS__; break; } \
    case 4: { constexpr int NAME = 4; __VA_ARGS__; break; } \
    default: { constexpr int NAME = 0; __VA_ARGS__; break; } \
  }

template <typename S, int L, bool LEN>
void soft_forward_lanes(const std::vector<Pair>& pairs, const S* Xp, const S* Yp, int64_t N,
                        int64_t M, int64_t D, double gamma, int64_t band, S* vp, S* lp) {
  const int64_t P = (int64_t)pairs.size();
  for_groups<S, L>(pairs, [&](int64_t start) {
    Group<S, L> g;
    pack<S, L>(g, pairs, start, P, Xp, Yp, N, M, D, band);
    S v[L], ln[L];
    DISPATCH_D(D, DC, soft_group<S, L, DC, LEN>(g, (S)gamma, D, v, ln));
    for (int l = 0; l < g.count; ++l) {
      vp[g.pid[l]] = v[l];
      if (LEN) lp[g.pid[l]] = ln[l];
    }
  });
}

template <typename S>
std::vector<torch::Tensor> soft_forward_impl(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                             torch::Tensor yl, torch::Tensor ix,
                                             torch::Tensor iy, double gamma, int64_t band,
                                             bool want_len) {
  const auto pairs = make_pairs(xl, yl, ix, iy);
  const int64_t P = (int64_t)pairs.size(), N = X.size(1), M = Y.size(1), D = X.size(2);
  auto values = torch::zeros({P}, X.options());
  auto lengths = torch::zeros({want_len ? P : 0}, X.options());
  S* vp = values.data_ptr<S>();
  S* lp = want_len ? lengths.data_ptr<S>() : nullptr;
  const S* Xp = X.data_ptr<S>();
  const S* Yp = Y.data_ptr<S>();
  if (want_len)  // more live values per lane: fewer lanes keep them in registers
    soft_forward_lanes<S, Lanes<S>::len, true>(pairs, Xp, Yp, N, M, D, gamma, band, vp, lp);
  else
    soft_forward_lanes<S, Lanes<S>::fwd, false>(pairs, Xp, Yp, N, M, D, gamma, band, vp, lp);
  return {values, lengths};
}

template <typename S>
std::vector<torch::Tensor> soft_backward_impl(torch::Tensor X, torch::Tensor Y,
                                              torch::Tensor xl, torch::Tensor yl,
                                              torch::Tensor ix, torch::Tensor iy, double gamma,
                                              int64_t band, torch::Tensor gout) {
  constexpr int L = Lanes<S>::bwd;
  const auto pairs = make_pairs(xl, yl, ix, iy);
  const int64_t P = (int64_t)pairs.size(), N = X.size(1), M = Y.size(1), D = X.size(2);
  auto gxp = torch::zeros({P, N, D}, X.options());  // per-pair gradients, reduced below
  auto gyp = torch::zeros({P, M, D}, X.options());
  S* gx = gxp.data_ptr<S>();
  S* gy = gyp.data_ptr<S>();
  const S* go = gout.data_ptr<S>();
  const S* Xp = X.data_ptr<S>();
  const S* Yp = Y.data_ptr<S>();
  for_groups<S, L>(pairs, [&](int64_t start) {
    Group<S, L> g;
    pack<S, L>(g, pairs, start, P, Xp, Yp, N, M, D, band);
    S gol[L];
    for (int l = 0; l < L; ++l) gol[l] = l < g.count ? go[g.pid[l]] : (S)0;
    std::vector<S> gxl, gyl;
    DISPATCH_D(D, DC, soft_backward_group<S, L, DC>(g, (S)gamma, D, gol, gxl, gyl));
    for (int l = 0; l < g.count; ++l) {
      S* ox = gx + g.pid[l] * N * D;
      S* oy = gy + g.pid[l] * M * D;
      for (int64_t i = 0; i < g.n[l]; ++i)
        for (int64_t d = 0; d < D; ++d) ox[i * D + d] = gxl[(i * D + d) * L + l];
      for (int64_t j = 0; j < g.m[l]; ++j)
        for (int64_t d = 0; d < D; ++d) oy[j * D + d] = gyl[(j * D + d) * L + l];
    }
  });
  auto gX = torch::zeros_like(X).index_add_(0, ix, gxp);
  auto gY = torch::zeros_like(Y).index_add_(0, iy, gyp);
  return {gX, gY};
}

template <typename S>
std::vector<torch::Tensor> hard_forward_impl(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                             torch::Tensor yl, torch::Tensor ix,
                                             torch::Tensor iy, int64_t band) {
  constexpr int L = Lanes<S>::fwd;
  const auto pairs = make_pairs(xl, yl, ix, iy);
  const int64_t P = (int64_t)pairs.size(), N = X.size(1), M = Y.size(1), D = X.size(2);
  auto values = torch::zeros({P}, X.options());
  auto lengths = torch::zeros({P}, X.options());
  S* vp = values.data_ptr<S>();
  S* lp = lengths.data_ptr<S>();
  const S* Xp = X.data_ptr<S>();
  const S* Yp = Y.data_ptr<S>();
  for_groups<S, L>(pairs, [&](int64_t start) {
    Group<S, L> g;
    pack<S, L>(g, pairs, start, P, Xp, Yp, N, M, D, band);
    S v[L], ln[L];
    DISPATCH_D(D, DC, hard_group<S, L, DC>(g, D, v, ln));
    for (int l = 0; l < g.count; ++l) {
      vp[g.pid[l]] = v[l];
      lp[g.pid[l]] = ln[l];
    }
  });
  return {values, lengths};
}

std::vector<torch::Tensor> soft_forward(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                        torch::Tensor yl, torch::Tensor ix, torch::Tensor iy,
                                        double gamma, int64_t band, bool want_len) {
  check_inputs(X, Y, xl, yl, ix, iy);
  if (X.scalar_type() == torch::kDouble)
    return soft_forward_impl<double>(X, Y, xl, yl, ix, iy, gamma, band, want_len);
  TORCH_CHECK(X.scalar_type() == torch::kFloat, "float32 or float64 expected");
  return soft_forward_impl<float>(X, Y, xl, yl, ix, iy, gamma, band, want_len);
}

std::vector<torch::Tensor> soft_backward(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                         torch::Tensor yl, torch::Tensor ix, torch::Tensor iy,
                                         double gamma, int64_t band, torch::Tensor gout) {
  check_inputs(X, Y, xl, yl, ix, iy);
  TORCH_CHECK(gout.scalar_type() == X.scalar_type() && gout.is_contiguous(), "bad grad_out");
  if (X.scalar_type() == torch::kDouble)
    return soft_backward_impl<double>(X, Y, xl, yl, ix, iy, gamma, band, gout);
  TORCH_CHECK(X.scalar_type() == torch::kFloat, "float32 or float64 expected");
  return soft_backward_impl<float>(X, Y, xl, yl, ix, iy, gamma, band, gout);
}

std::vector<torch::Tensor> hard_forward(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                        torch::Tensor yl, torch::Tensor ix, torch::Tensor iy,
                                        int64_t band) {
  check_inputs(X, Y, xl, yl, ix, iy);
  if (X.scalar_type() == torch::kDouble)
    return hard_forward_impl<double>(X, Y, xl, yl, ix, iy, band);
  TORCH_CHECK(X.scalar_type() == torch::kFloat, "float32 or float64 expected");
  return hard_forward_impl<float>(X, Y, xl, yl, ix, iy, band);
}

// The cells' exp and log on a tensor, for the accuracy test (tests/test_dtw.py): "exp" takes
// x in [exp_floor, 0] (clamped into it, as the cells do), "log" x in [1, 3], "inv" the 1/x
// that log_1_to_3 returns beside the log. Both types: the float versions are what
// INLINE_MATH_F=1 selects.
template <typename S>
void cell_math_impl(const S* __restrict x, S* __restrict out, int64_t n, int which) {
  constexpr S FLOOR = Lanes<S>::exp_floor;
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    S inv;
    const S lg = log_1_to_3(x[i], inv);
    out[i] = which == 0 ? exp_nonpositive(std::min((S)0, std::max(FLOOR, x[i])))
                        : (which == 1 ? lg : inv);
  }
}

torch::Tensor cell_math(torch::Tensor x, const std::string& which) {
  TORCH_CHECK(x.device().is_cpu() && x.is_contiguous(), "contiguous CPU tensor expected");
  TORCH_CHECK(which == "exp" || which == "log" || which == "inv",
              "which must be 'exp', 'log' or 'inv'");
  const int w = which == "exp" ? 0 : (which == "log" ? 1 : 2);
  auto out = torch::empty_like(x);
  if (x.scalar_type() == torch::kDouble) {
    cell_math_impl<double>(x.data_ptr<double>(), out.data_ptr<double>(), x.numel(), w);
  } else {
    TORCH_CHECK(x.scalar_type() == torch::kFloat, "float32 or float64 expected");
    cell_math_impl<float>(x.data_ptr<float>(), out.data_ptr<float>(), x.numel(), w);
  }
  return out;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("soft_forward", &soft_forward, "soft-DTW values (and soft path lengths) of pairs");
  m.def("soft_backward", &soft_backward, "gradients of sum_p gout_p * sdtw_p in X and Y");
  m.def("hard_forward", &hard_forward, "squared DTW costs and optimal path lengths of pairs");
  m.def("cell_math", &cell_math, "the cells' inline exp / log / 1/x on a tensor (for tests)");
}
