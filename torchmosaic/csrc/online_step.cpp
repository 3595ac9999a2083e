// One online MOSAIC step (Algorithm 2, lines 4-16) in compiled code.
//
// The coefficients are not derived here. torchmosaic/mosaic/online.py builds every query's
// columns against phi(u) = [1, u, u_i u_j (i <= j, row-major)] from gmm/density.py's
// quadratic form (the same QueryColumns that gmm/quadratic.py's CompiledQuery evaluates),
// and hands them over as dense arrays. This file only evaluates them: one product per
// query, each group's log-sum-exp with its own maximum (so no underflow rescue is needed),
// the filter, the desired next state, the chained action channels and the blend (eq. 14).
// Plain IEEE arithmetic: built without -ffast-math, exp and log from libm.

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

namespace py = pybind11;
using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IndexArray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

namespace {

std::vector<double> to_vector(const Array& a) {
  return std::vector<double>(a.data(), a.data() + a.size());
}

// Groups of mixtures over the same n variables, evaluated at one query u by one product.
struct Query {
  int n = 0;   // variables
  int F = 0;   // 1 + n + n (n + 1) / 2 features
  int K = 0;   // components, all groups
  int m = 0;   // values per component
  int C = 0;   // columns: K log terms, then K * m values
  std::vector<double> W;          // (rows, C) row-major: the rows of phi that any column reads
  std::vector<int> rows;          // which feature each row of W multiplies (rows[0] = 0)
  std::vector<int> offsets;       // (G + 1,) each group's first component
  std::vector<int> ex_index;      // components evaluated in the exact whitened form
  int ex_g = 0;                   // rows of each whitening matrix
  std::vector<double> ex_whiten;  // (R, ex_g, n)
  std::vector<double> ex_shift;   // (R, ex_g)
  std::vector<double> ex_peak;    // (R,) log w_r - log|L_r| - g/2 log(2 pi)
  std::vector<double> phi, out, terms;

  Query() = default;
  Query(const Array& matrix, const IndexArray& group_offsets, int values, const IndexArray& index,
        const Array& whiten, const Array& shift, const Array& peak) {
    if (matrix.ndim() != 2) throw std::invalid_argument("matrix must be (F, C)");
    F = static_cast<int>(matrix.shape(0));
    C = static_cast<int>(matrix.shape(1));
    n = static_cast<int>(std::lround((std::sqrt(8.0 * F + 1.0) - 3.0) / 2.0));
    if (1 + n + n * (n + 1) / 2 != F) throw std::invalid_argument("F is no phi length");
    m = values;
    K = C / (1 + m);
    if (K * (1 + m) != C) throw std::invalid_argument("C must be K (1 + m)");
    // keep only the features some column reads: a chained channel's columns, for one,
    // read neither a_{t-1} nor its products, so about half of phi drops out (exact: the
    // skipped terms are 0 * finite)
    const double* full = matrix.data();
    for (int r = 0; r < F; ++r) {
      bool used = r == 0;
      for (int c = 0; c < C && !used; ++c) used = full[static_cast<size_t>(r) * C + c] != 0.0;
      if (!used) continue;
      rows.push_back(r);
      W.insert(W.end(), full + static_cast<size_t>(r) * C, full + static_cast<size_t>(r + 1) * C);
    }
    offsets.assign(group_offsets.data(), group_offsets.data() + group_offsets.size());
    if (offsets.size() < 2 || offsets.front() != 0 || offsets.back() != K)
      throw std::invalid_argument("offsets must run from 0 to K");
    ex_index.assign(index.data(), index.data() + index.size());
    if (!ex_index.empty()) {
      if (whiten.ndim() != 3 || whiten.shape(0) != static_cast<py::ssize_t>(ex_index.size()) ||
          whiten.shape(2) != n)
        throw std::invalid_argument("whiten must be (R, g, n)");
      ex_g = static_cast<int>(whiten.shape(1));
      ex_whiten = to_vector(whiten);
      ex_shift = to_vector(shift);
      ex_peak = to_vector(peak);
    }
    phi.assign(F, 0.0);
    phi[0] = 1.0;
    out.assign(C, 0.0);
    terms.assign(K, 0.0);
  }

  int groups() const { return static_cast<int>(offsets.size()) - 1; }

  // out = phi(u) @ W, with the exact components' log terms replaced
  void evaluate(const double* u) {
    double* p = phi.data();
    for (int i = 0; i < n; ++i) p[1 + i] = u[i];
    int f = 1 + n;
    for (int i = 0; i < n; ++i)
      for (int j = i; j < n; ++j) p[f++] = u[i] * u[j];
    double* o = out.data();
    const double* w = W.data();
    for (int c = 0; c < C; ++c) o[c] = w[c];              // phi[0] = 1
    const int n_rows = static_cast<int>(rows.size());
    for (int r = 1; r < n_rows; ++r) {
      const double pr = p[rows[r]];
      const double* row = w + static_cast<size_t>(r) * C;
      for (int c = 0; c < C; ++c) o[c] += pr * row[c];
    }
    const int R = static_cast<int>(ex_index.size());
    for (int r = 0; r < R; ++r) {
      const double* wr = ex_whiten.data() + static_cast<size_t>(r) * ex_g * n;
      double q = 0.0;
      for (int a = 0; a < ex_g; ++a) {
        double z = ex_shift[static_cast<size_t>(r) * ex_g + a];
        for (int b = 0; b < n; ++b) z += wr[a * n + b] * u[b];
        q += z * z;
      }
      o[ex_index[r]] = ex_peak[r] - 0.5 * q;
    }
  }

  // group g's terms exp(log term - its maximum) into `terms`; returns that maximum
  double group_terms(int g) {
    const int lo = offsets[g], hi = offsets[g + 1];
    double top = -std::numeric_limits<double>::infinity();
    for (int k = lo; k < hi; ++k) top = std::max(top, out[k]);
    if (!std::isfinite(top)) top = std::isnan(top) ? top : 0.0;  // all -inf: stays -inf
    for (int k = lo; k < hi; ++k) terms[k] = std::exp(out[k] - top);
    return top;
  }

  // log of group g's sum of exp(log terms): the mixture's log-density
  double log_sum(int g) {
    const double top = group_terms(g);
    double total = 0.0;
    for (int k = offsets[g]; k < offsets[g + 1]; ++k) total += terms[k];
    return total > 0.0 ? std::log(total) + top : -std::numeric_limits<double>::infinity();
  }

  // group g's mean of its components' m values under its normalized terms (eqs. 10, 12)
  void group_mean(int g, double* dest) {
    group_terms(g);
    double total = 0.0;
    for (int o = 0; o < m; ++o) dest[o] = 0.0;
    const double* values = out.data() + K;
    for (int k = offsets[g]; k < offsets[g + 1]; ++k) {
      const double t = terms[k];
      total += t;
      for (int o = 0; o < m; ++o) dest[o] += t * values[static_cast<size_t>(k) * m + o];
    }
    for (int o = 0; o < m; ++o) dest[o] /= total;
  }
};

// numpy.interp for one float, held at the ends (as online.py's interp_float)
double interp(double x, const std::vector<double>& xp, const std::vector<double>& fp) {
  const size_t n = xp.size();
  if (n == 0)   // ValueError in Python, as interp_float's
    throw std::invalid_argument("interp_float: xp is empty (a module without a reference)");
  if (x > xp[n - 1]) return fp[n - 1];
  if (x < xp[0]) return fp[0];
  const size_t j = static_cast<size_t>(std::upper_bound(xp.begin(), xp.end(), x) - xp.begin()) - 1;
  if (j >= n - 1 || xp[j] == x) return fp[j];
  const double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
  double value = slope * (x - xp[j]) + fp[j];
  if (std::isnan(value)) {
    value = slope * (x - xp[j + 1]) + fp[j + 1];
    if (std::isnan(value) && fp[j] == fp[j + 1]) value = fp[j];
  }
  return value;
}

enum Desired { GIVEN = 0, REFERENCE = 1, PROGRESS = 2 };

class Step {
 public:
  Step(int n_modules, int d_s, int d_a, double floor, Array x, Array s_next)
      : K_(n_modules), ds_(d_s), da_(d_a), floor_(floor), x_buffer_(x), s_next_buffer_(s_next) {
    if (x.size() != 2 * d_s + d_a || s_next.size() != d_s)
      throw std::invalid_argument("x must hold 2 d_s + d_a values and s_next d_s");
    x_ = x_buffer_.mutable_data();
    s_next_ = s_next_buffer_.mutable_data();
    chained_.assign(K_, 0);
    chain_.resize(std::max(d_a - 1, 0), std::vector<Query>(K_));
    progress_x_.resize(K_);
    progress_f_.resize(K_);
    log_lik_.assign(K_, 0.0);
    used_.assign(K_, 0.0);
    commands_.assign(static_cast<size_t>(K_) * d_a, 0.0);
    chain_u_.assign(2 * d_s + 2 * d_a, 0.0);
  }

  void set_forward(Query q, bool conditional) {
    if (q.n != 2 * ds_ + da_ || q.groups() != (conditional ? 2 : 1) * K_ || q.m != 0)
      throw std::invalid_argument("forward query: wrong variables, groups or values");
    forward_ = std::move(q);
    conditional_ = conditional;
  }

  // every module's command, or (one value per component) every chaining module's channel 0
  void set_inverse(Query q) {
    if (q.n != 2 * ds_ + da_ || q.groups() != K_ || (q.m != da_ && q.m != 1))
      throw std::invalid_argument("inverse query: wrong variables, groups or values");
    inverse_ = std::move(q);
  }

  // module i's action channel j >= 1 given its channels 0..j-1 (inputs="chain")
  void set_chain(int module, int j, Query q) {
    if (module < 0 || module >= K_ || j < 1 || j >= da_ || q.n != 2 * ds_ + da_ + j ||
        q.groups() != 1 || q.m != 1)
      throw std::invalid_argument("chain query: wrong module, channel, variables or values");
    chain_[j - 1][module] = std::move(q);
    chained_[module] = 1;
  }

  // (L, K, d_s) reference increments, each module's held at its last value
  void set_reference(const Array& increments) {
    increments_ = to_vector(increments);
    n_reference_ = static_cast<int>(increments_.size() / (static_cast<size_t>(K_) * ds_));
  }

  // desired="progress": d_s = 1, module i's (angles, increments); d_s > 1, its reference
  // states (M, d_s) and increments (M, d_s)
  void set_progress(int module, const Array& x, const Array& f) {
    progress_x_.at(module) = to_vector(x);
    progress_f_.at(module) = to_vector(f);
  }

  // One step on the query in the x buffer (s_t, s_prev, a_prev) and, for desired=GIVEN,
  // s_next. `state` holds the K doubles of the filter's state (updated in place);
  // `has_state` says whether it holds one yet. Returns None, touching nothing, when the
  // query is not finite; else (action (d_a,), responsibilities used (K,)), new arrays.
  py::object step(py::array_t<double, py::array::c_style> state_array, bool has_state,
                  int64_t n, double alpha, bool filter_log_likelihood, bool hard_switch,
                  int desired) {
    if (state_array.size() != K_) throw std::invalid_argument("state must hold K values");
    double* state = state_array.mutable_data();
    const int nx = 2 * ds_ + da_;
    double check = 0.0;
    for (int i = 0; i < nx; ++i) check += x_[i] * x_[i];
    if (desired == GIVEN)
      for (int i = 0; i < ds_; ++i) check += s_next_[i] * s_next_[i];
    if (!std::isfinite(check)) return py::none();

    // forward models: each module's log-likelihood (eq. 13), joint or conditional
    forward_.evaluate(x_);
    for (int k = 0; k < K_; ++k) {
      log_lik_[k] = forward_.log_sum(k);
      if (conditional_) log_lik_[k] -= forward_.log_sum(K_ + k);
    }
    const bool blend = has_state && alpha != 0.0;
    if (filter_log_likelihood) {
      double top = log_lik_[0];
      for (int k = 1; k < K_; ++k) top = std::max(top, log_lik_[k]);
      const double floor = top - floor_;
      for (int k = 0; k < K_; ++k) {
        const double v = log_lik_[k] > floor ? log_lik_[k] : floor;
        state[k] = blend ? alpha * state[k] + (1.0 - alpha) * v : v;
      }
      softmax(state, used_.data());
    } else {
      softmax(log_lik_.data(), used_.data());
      for (int k = 0; k < K_; ++k) {
        state[k] = blend ? alpha * state[k] + (1.0 - alpha) * used_[k] : used_[k];
        used_[k] = state[k];
      }
    }
    if (hard_switch) {
      int best = 0;
      for (int k = 1; k < K_; ++k)
        if (used_[k] > used_[best]) best = k;
      for (int k = 0; k < K_; ++k) used_[k] = k == best ? 1.0 : 0.0;
    }

    // the desired next state s*_{t+1} takes s_prev's place in the query
    double* middle = x_ + ds_;
    if (desired == GIVEN) {
      for (int i = 0; i < ds_; ++i) middle[i] = s_next_[i];
    } else if (desired == REFERENCE) {
      const int64_t row = std::min<int64_t>(n, n_reference_ - 1);
      const double* column = increments_.data() + static_cast<size_t>(row) * K_ * ds_;
      for (int i = 0; i < ds_; ++i) {
        double total = 0.0;
        for (int k = 0; k < K_; ++k) total += used_[k] * column[k * ds_ + i];
        middle[i] = x_[i] + total;
      }
    } else {
      progress_column(middle);
    }

    // inverse models: each module's command (eqs. 8-12), channel by channel where chained
    inverse_.evaluate(x_);
    for (int k = 0; k < K_; ++k) inverse_.group_mean(k, commands_.data() + k * da_);
    if (inverse_.m != da_ && !std::all_of(chained_.begin(), chained_.end(), [](char c) { return c; }))
      throw std::logic_error("an inverse query of one value per component needs every module "
                             "chained");
    for (int j = 1; j < da_; ++j) {
      for (int k = 0; k < K_; ++k) {
        if (!chained_[k]) continue;
        double* u = chain_u_.data();
        for (int i = 0; i < nx; ++i) u[i] = x_[i];
        for (int i = 0; i < j; ++i) u[nx + i] = commands_[k * da_ + i];
        Query& q = chain_[j - 1][k];
        q.evaluate(u);
        q.group_mean(0, commands_.data() + k * da_ + j);
      }
    }
    py::array_t<double> action_array(da_), weights_array(K_);
    double* action = action_array.mutable_data();
    for (int o = 0; o < da_; ++o) {                        // eq. 14
      double total = 0.0;
      for (int k = 0; k < K_; ++k) total += used_[k] * commands_[k * da_ + o];
      action[o] = total;
    }
    std::copy(used_.begin(), used_.end(), weights_array.mutable_data());
    return py::make_tuple(std::move(action_array), std::move(weights_array));
  }

 private:
  void softmax(const double* v, double* out) const {
    double top = v[0];
    for (int k = 1; k < K_; ++k) top = std::max(top, v[k]);
    double total = 0.0;
    for (int k = 0; k < K_; ++k) total += (out[k] = std::exp(v[k] - top));
    for (int k = 0; k < K_; ++k) out[k] /= total;
  }

  // desired="progress": s_t plus the blend of each module's reference increment where s_t
  // has got to (d_s = 1: interpolated in its angle table; d_s > 1: the nearest sample's)
  void progress_column(double* middle) {
    if (ds_ == 1) {
      const double s = x_[0];
      double total = 0.0;
      for (int k = 0; k < K_; ++k) total += used_[k] * interp(s, progress_x_[k], progress_f_[k]);
      middle[0] = s + total;
      return;
    }
    std::vector<double>& column = column_;
    column.assign(static_cast<size_t>(K_) * ds_, std::numeric_limits<double>::quiet_NaN());
    for (int k = 0; k < K_; ++k) {
      const std::vector<double>& states = progress_x_[k];
      const size_t M = states.size() / ds_;
      if (M == 0) continue;
      size_t best = 0;
      double best_d = std::numeric_limits<double>::infinity();
      for (size_t r = 0; r < M; ++r) {
        double d = 0.0;
        for (int i = 0; i < ds_; ++i) {
          const double e = states[r * ds_ + i] - x_[i];
          d += e * e;
        }
        if (d < best_d) {
          best_d = d;
          best = r;
        }
      }
      for (int i = 0; i < ds_; ++i) column[k * ds_ + i] = progress_f_[k][best * ds_ + i];
    }
    for (int i = 0; i < ds_; ++i) {
      double total = 0.0;
      for (int k = 0; k < K_; ++k) total += used_[k] * column[k * ds_ + i];
      middle[i] = x_[i] + total;
    }
  }

  int K_, ds_, da_;
  double floor_;
  Array x_buffer_, s_next_buffer_;   // held, so that the pointers below stay valid
  double* x_ = nullptr;
  double* s_next_ = nullptr;
  bool conditional_ = false;
  Query forward_, inverse_;
  std::vector<std::vector<Query>> chain_;
  std::vector<char> chained_;
  std::vector<double> increments_;
  int n_reference_ = 0;
  std::vector<std::vector<double>> progress_x_, progress_f_;
  std::vector<double> log_lik_, used_, commands_, chain_u_, column_;
};

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "torchmosaic's online MOSAIC step (see torchmosaic/mosaic/online.py)";
  py::class_<Query>(m, "Query")
      .def(py::init<const Array&, const IndexArray&, int, const IndexArray&, const Array&,
                    const Array&, const Array&>(),
           py::arg("matrix"), py::arg("offsets"), py::arg("n_values"), py::arg("exact_index"),
           py::arg("exact_whiten"), py::arg("exact_shift"), py::arg("exact_peak"))
      .def_readonly("n_variables", &Query::n)
      .def_readonly("n_components", &Query::K);
  py::class_<Step>(m, "Step")
      .def(py::init<int, int, int, double, Array, Array>(), py::arg("n_modules"),
           py::arg("d_s"), py::arg("d_a"), py::arg("floor"), py::arg("x"), py::arg("s_next"))
      .def("set_forward", &Step::set_forward)
      .def("set_inverse", &Step::set_inverse)
      .def("set_chain", &Step::set_chain)
      .def("set_reference", &Step::set_reference)
      .def("set_progress", &Step::set_progress)
      .def("step", &Step::step);
}
