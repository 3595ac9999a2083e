// Soft-DTW / DTW CPU kernel for torchmosaic: pairs in SIMD lanes.
//
// A group of LANES pairs (8 for double, 16 for float: one 512-bit register) is computed
// together; every DP cell is a short loop over the lanes with a compile-time trip count, so
// the compiler vectorises it, including exp/log through glibc's libmvec (-O3 -ffast-math).
// The feature loop has a compile-time bound for D = 1..4 (generic fallback otherwise).
// Groups are formed from pairs sorted by length, so lanes do little padded work, and run in
// parallel with at::parallel_for.
//
// -ffast-math safety: no infinities are used. The DP boundary is a large finite sentinel
// (BIG); softmin(a, b, c) = m - g log(1 + exp((m - u)/g) + exp((m - v)/g)) with m the
// smallest and u, v the two others (2 exps per cell), so every exp argument is <= 0 and the
// log argument is in [1, 3]. Backward weights exp(min(0, .)) are <= 1. Exp arguments are
// also clamped from below (Lanes::exp_floor), see there.
//
// Layouts: X (Bx, N, D), Y (By, M, D) contiguous; pair p compares X[ix[p], :xl[ix[p]]] with
// Y[iy[p], :yl[iy[p]]]. Band: Sakoe-Chiba radius r >= 0 with tslearn's convention
// (min(0, m-n) - r <= j - i <= max(0, m-n) + r), r < 0 for none.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <vector>

#ifndef EXP_FLOOR_D
#define EXP_FLOOR_D -60.0
#endif

namespace {

template <typename S> struct Lanes;
// big: finite stand-in for +inf. exp_floor: exp arguments are clamped from below here, where
// exp() is below the type's rounding next to 1 (e^-60 ~ 1e-26, e^-30 ~ 1e-13), so values
// are unchanged at working precision while libmvec stays on its fast path (it falls back to
// scalar code for lanes whose argument underflows).
template <> struct Lanes<double> {
  static constexpr int value = 8;
  static constexpr double big = 1e300;
  static constexpr double exp_floor = EXP_FLOOR_D;
};
template <> struct Lanes<float> {
  static constexpr int value = 16;
  static constexpr float big = 1e30f;
  static constexpr float exp_floor = -30.0f;
};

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
    const S tot = (S)1 + std::exp(std::max(FLOOR, (mn - u) * inv_g)) +
                  std::exp(std::max(FLOOR, (mn - M1) * inv_g));
    const S v = mn - gamma * std::log(tot) + cost[l];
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
    const S eu = std::exp(std::max(FLOOR, (mn - u) * inv_g));
    const S ev = std::exp(std::max(FLOOR, (mn - M1) * inv_g));
    const S tot = (S)1 + eu + ev;
    const S v = mn - gamma * std::log(tot) + cost[l];
    const bool in = (off >= lo[l]) & (off <= hi[l]);
    out[l] = in ? std::min(v, BIG) : BIG;
    lout[l] = (S)1 + (lmn + eu * lu2 + ev * lM1) / tot;
  }
}

// Forward soft-DTW over one group, rows i = 1..nmax. With FULL the whole R table
// ((nmax+1) x (mmax+1) x L) is written to `table`; otherwise two rows are kept.
// With LEN the soft path length recursion P = 1 + sum p_pred P_pred runs alongside.
template <typename S, int L, int DC, bool LEN, bool FULL>
void soft_group(const Group<S, L>& g, S gamma, int64_t D, S* out_val, S* out_len,
                std::vector<S>& table) {
  constexpr S BIG = Lanes<S>::big;
  const int64_t W = g.mmax + 1;
  std::vector<S> rows;
  S* R0;
  S* R1;
  if (FULL) {
    table.resize((size_t)(g.nmax + 1) * W * L);
    R0 = table.data();
    R1 = nullptr;
  } else {
    rows.resize((size_t)2 * W * L);
    R0 = rows.data();
    R1 = rows.data() + W * L;
  }
  std::vector<S> prow, pcur;
  if (LEN) { prow.assign(W * L, (S)0); pcur.assign(W * L, (S)0); }
  for (int l = 0; l < L; ++l) R0[l] = 0;
  for (int64_t j = 1; j < W; ++j)
    for (int l = 0; l < L; ++l) R0[j * L + l] = BIG;
  const S inv_g = (S)1 / gamma;
  alignas(64) S cost[L];
  for (int64_t i = 1; i <= g.nmax; ++i) {
    S* prev = FULL ? R0 + (i - 1) * W * L : ((i & 1) ? R0 : R1);
    S* cur = FULL ? R0 + i * W * L : ((i & 1) ? R1 : R0);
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

// Backward cell for all lanes: E(i, j) from its successors (i+1, j), (i, j+1), (i+1, j+1),
// with weights exp((s_succ - R(i, j)) / gamma) <= 1, s = R - cost the successor's softmin.
template <typename S, int L>
__attribute__((always_inline)) inline void back_cell(const S* __restrict rc, const S* __restrict ed, const S* __restrict sd,
                      const S* __restrict er, const S* __restrict sr, const S* __restrict eg,
                      const S* __restrict sg, const S* __restrict cost, const Group<S, L>& g,
                      int64_t i, int64_t j, S inv_g, S* __restrict ec, S* __restrict sc) {
  constexpr S FLOOR = Lanes<S>::exp_floor;
  const S off = (S)(j - i);
#pragma omp simd
  for (int l = 0; l < L; ++l) {
    const S r = rc[l];
    const S wd = std::exp(std::min((S)0, std::max(FLOOR, (sd[l] - r) * inv_g)));
    const S wr = std::exp(std::min((S)0, std::max(FLOOR, (sr[l] - r) * inv_g)));
    const S wg = std::exp(std::min((S)0, std::max(FLOOR, (sg[l] - r) * inv_g)));
    S e = ed[l] * wd + er[l] * wr + eg[l] * wg;
    const bool inside = (i <= g.n[l]) & (j <= g.m[l]) & (off >= g.lo[l]) & (off <= g.hi[l]);
    const bool end = (i == g.n[l]) & (j == g.m[l]);
    e = end ? (S)1 : (inside ? e : (S)0);
    ec[l] = e;
    sc[l] = inside ? r - cost[l] : (S)0;
  }
}

// d/dx_i += 2 gout E(i, j) (x_i - y_j), d/dy_j -= the same, for all lanes.
template <typename S, int L, int DC>
__attribute__((always_inline)) inline void grad_cell(const S* __restrict ec, const S* __restrict go, const S* __restrict xi,
                      const S* __restrict yj, S* __restrict gxi, S* __restrict gyj,
                      int64_t Drt) {
  const int64_t D = DC > 0 ? DC : Drt;
  for (int64_t d = 0; d < D; ++d) {
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      const S t = ec[l] * go[l] * (xi[d * L + l] - yj[d * L + l]);
      gxi[d * L + l] += t;
      gyj[d * L + l] -= t;
    }
  }
}

// Backward for one group: recompute R, then the expected alignment E row by row from the
// end cell, accumulating d/dx and d/dy of sum_l gout_l * sdtw_l into packed gradients.
template <typename S, int L, int DC>
void soft_backward_group(const Group<S, L>& g, S gamma, int64_t D, const S* gout,
                         std::vector<S>& table, std::vector<S>& gxp, std::vector<S>& gyp) {
  S dummy_v[L], dummy_l[L];
  soft_group<S, L, DC, false, true>(g, gamma, D, dummy_v, dummy_l, table);
  const int64_t W = g.mmax + 1;
  const S* R = table.data();
  const S inv_g = (S)1 / gamma;
  // rows of E and of the soft minimum s = R - cost, for rows i (cur) and i + 1 (next);
  // index j in 0..mmax+1, entries beyond the lane's lengths stay 0.
  std::vector<S> e_next((W + 1) * L, (S)0), e_cur((W + 1) * L, (S)0);
  std::vector<S> s_next((W + 1) * L, (S)0), s_cur((W + 1) * L, (S)0);
  gxp.assign((size_t)g.nmax * D * L, (S)0);
  gyp.assign((size_t)g.mmax * D * L, (S)0);
  alignas(64) S cost[L];
  alignas(64) S go[L];
  for (int l = 0; l < L; ++l) go[l] = l < g.count ? (S)2 * gout[l] : (S)0;
  for (int64_t i = g.nmax; i >= 1; --i) {
    const S* Ri = R + i * W * L;
    const S* xi = g.xp.data() + (i - 1) * D * L;
    S* gxi = gxp.data() + (i - 1) * D * L;
    for (int l = 0; l < L; ++l) { e_cur[W * L + l] = 0; s_cur[W * L + l] = 0; }
    for (int64_t j = g.mmax; j >= 1; --j) {
      const S* yj = g.yp.data() + (j - 1) * D * L;
      lane_cost<S, L, DC>(cost, xi, yj, D);
      S* ec = e_cur.data() + j * L;
      back_cell<S, L>(Ri + j * L, e_next.data() + j * L, s_next.data() + j * L,
                      e_cur.data() + (j + 1) * L, s_cur.data() + (j + 1) * L,
                      e_next.data() + (j + 1) * L, s_next.data() + (j + 1) * L, cost, g,
                      i, j, inv_g, ec, s_cur.data() + j * L);
      grad_cell<S, L, DC>(ec, go, xi, yj, gxi, gyp.data() + (j - 1) * D * L, D);
    }
    std::swap(e_next, e_cur);
    std::swap(s_next, s_cur);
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

template <typename S>
std::vector<torch::Tensor> soft_forward_impl(torch::Tensor X, torch::Tensor Y, torch::Tensor xl,
                                             torch::Tensor yl, torch::Tensor ix,
                                             torch::Tensor iy, double gamma, int64_t band,
                                             bool want_len) {
  constexpr int L = Lanes<S>::value;
  const auto pairs = make_pairs(xl, yl, ix, iy);
  const int64_t P = (int64_t)pairs.size(), N = X.size(1), M = Y.size(1), D = X.size(2);
  auto values = torch::zeros({P}, X.options());
  auto lengths = torch::zeros({want_len ? P : 0}, X.options());
  S* vp = values.data_ptr<S>();
  S* lp = want_len ? lengths.data_ptr<S>() : nullptr;
  const S* Xp = X.data_ptr<S>();
  const S* Yp = Y.data_ptr<S>();
  for_groups<S, L>(pairs, [&](int64_t start) {
    Group<S, L> g;
    pack<S, L>(g, pairs, start, P, Xp, Yp, N, M, D, band);
    S v[L], ln[L];
    std::vector<S> table;
    DISPATCH_D(D, DC, {
      if (want_len) soft_group<S, L, DC, true, false>(g, (S)gamma, D, v, ln, table);
      else soft_group<S, L, DC, false, false>(g, (S)gamma, D, v, ln, table);
    });
    for (int l = 0; l < g.count; ++l) {
      vp[g.pid[l]] = v[l];
      if (want_len) lp[g.pid[l]] = ln[l];
    }
  });
  return {values, lengths};
}

template <typename S>
std::vector<torch::Tensor> soft_backward_impl(torch::Tensor X, torch::Tensor Y,
                                              torch::Tensor xl, torch::Tensor yl,
                                              torch::Tensor ix, torch::Tensor iy, double gamma,
                                              int64_t band, torch::Tensor gout) {
  constexpr int L = Lanes<S>::value;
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
    std::vector<S> table, gxl, gyl;
    DISPATCH_D(D, DC, soft_backward_group<S, L, DC>(g, (S)gamma, D, gol, table, gxl, gyl));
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
  constexpr int L = Lanes<S>::value;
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

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("soft_forward", &soft_forward, "soft-DTW values (and soft path lengths) of pairs");
  m.def("soft_backward", &soft_backward, "gradients of sum_p gout_p * sdtw_p in X and Y");
  m.def("hard_forward", &hard_forward, "squared DTW costs and optimal path lengths of pairs");
}
