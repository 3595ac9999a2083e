"""The online path of :meth:`MosaicMixer.step`: every module's models compiled into two queries.

Each forward model's log-density and each inverse model's GMR (eqs. 8, 12) are compiled
queries (:mod:`torchmosaic.gmm.quadratic`) in the physical step variables. The forward
models read ``x = (s_t, s_{t-1}, a_{t-1})``, the inverse models ``x = (s_t, s*_{t+1},
a_{t-1})``: ``n = 2 d_s + d_a`` numbers either way, so both share one buffer, whose middle
block holds ``s_{t-1}`` for the first product and ``s*_{t+1}`` (which depends on the
responsibilities the first gives) for the second. All modules' components are stacked in
each query's matrix, so a step is two products and a few reductions, with no loop over
modules or components. Under ``inputs="chain"`` each later action channel ``j`` adds one
query for all the chaining modules at once: each module reads its own
``(x, a^0_t, ..., a^{j-1}_t)``; the features of ``x`` are held once and each module's
``a^i_t`` and their products in its own block, so a step costs ``1 + d_a`` products
whatever the number of modules.

The coefficients are not derived here: the forward columns come from
:func:`~torchmosaic.gmm.quadratic.mixture_columns` (the mixture's quadratic form, from
:mod:`torchmosaic.gmm.density`), the inverse ones from the GMR's own
:meth:`~torchmosaic.gmm.regression.GaussianMixtureRegression.query_columns`, both re-expressed
in physical units by the models' affine maps.

Two evaluators read those columns. Where a C++ compiler is at hand, the whole step (the
forward products, the filter, s*, the inverse products channel by channel and the blend)
runs in ``csrc/online_step.cpp`` (:func:`step_extension`, built once and cached by
:mod:`torchmosaic._ext`), one call per step. Elsewhere, or with ``TORCHMOSAIC_NO_EXT=1``,
:class:`~torchmosaic.gmm.quadratic.CompiledQuery` evaluates them in numpy. Both give the
same numbers up to rounding (the compiled step takes each group's log-sum-exp about its
largest term, the numpy one about its largest normaliser); the tests run the step's
properties on both.
"""

from __future__ import annotations

from bisect import bisect_right

import numpy as np

from torchmosaic.gmm import GaussianMixture
from torchmosaic.gmm.quadratic import (
    CompiledQuery,
    QuadraticFeatures,
    QueryColumns,
    mixture_columns,
)

__all__ = ["forward_columns", "inverse_columns", "chain_query_columns", "interp_float"]


def interp_float(x: float, xp: list[float], fp: list[float]) -> float:
    """``numpy.interp(x, xp, fp)`` for one float on Python lists, with numpy's arithmetic
    (the same float for the same inputs): piecewise linear, held at the ends.

    Parameters
    ----------
    x : float
    xp : list of float
        Increasing abscissae, at least one.
    fp : list of float
        Their values.
    """
    n = len(xp)
    if n == 0:
        raise ValueError("interp_float: xp is empty (a module without a reference)")
    if x > xp[-1]:
        return fp[-1]
    if x < xp[0]:
        return fp[0]
    j = bisect_right(xp, x) - 1                       # xp[j] <= x < xp[j + 1]
    if j >= n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    value = slope * (x - xp[j]) + fp[j]
    if value != value:                                 # numpy's fallbacks for a NaN
        value = slope * (x - xp[j + 1]) + fp[j + 1]
        if value != value and fp[j] == fp[j + 1]:
            value = fp[j]
    return value


def forward_columns(model) -> tuple[QueryColumns, QueryColumns]:
    """A forward model's joint log-density and its inputs' marginal, in physical units.

    Parameters
    ----------
    model : ForwardModel

    Returns
    -------
    joint, marginal : QueryColumns
        Against ``phi(x)``, ``x = (s_t, s_prev, a_prev)``.
    """
    gmm = model.gmm
    a, b = model.affine_parameters()                       # z = a x + b
    log_w, means, cov = gmm.log_weights, gmm.means, gmm.covariances
    joint, center = mixture_columns(log_w, means, cov)
    joint = joint.reexpress(a, b - center, np.log(abs(np.linalg.det(a))))
    ins = list(model.INPUTS)
    marginal, center = mixture_columns(log_w, means[:, ins], cov[:, ins][:, :, ins])
    marginal = marginal.reexpress(a[ins], b[ins] - center,
                                  np.log(abs(np.linalg.det(a[np.ix_(ins, ins)]))))
    return joint, marginal


def inverse_columns(model) -> QueryColumns:
    """An inverse model's GMR (eq. 12's log numerators, the physical command of each
    component, eq. 8) against ``phi(x)``, ``x = (s_t, s_next, a_prev)``.

    Parameters
    ----------
    model : InverseModel
    """
    ins, outs, law = list(model.INPUTS), list(model.OUTPUTS), list(model.LAW)
    # the same conditioning as InverseModel.command (law: the inputs the means see)
    regression = model.gmm.condition(law, outs, gate_idx=list(model.GATE))
    columns, center = regression.query_columns()
    a, b = model.affine_parameters()
    columns = columns.reexpress(a[np.ix_(law, ins)], b[law] - center)
    # physical a_t = z_out * scale + loc + x[base]: still affine in x
    k, m = columns.n_components, columns.n_values
    values = columns.values.reshape(-1, k, m)
    values *= model.scale.detach().double().cpu().numpy()[outs]
    values[0] += model.loc.detach().double().cpu().numpy()[outs]
    base = model.base.tolist()
    for o, c in enumerate(outs):
        if base[c] >= 0:
            values[1 + ins.index(base[c]), :, o] += 1.0
    return columns


def chain_query_columns(model, j: int) -> QueryColumns:
    """Channel ``j``'s GMR under ``inputs="chain"`` (:meth:`InverseModel.chain_columns`):
    eq. 12's log numerators and each component's physical ``a^j_t`` against ``phi(x)``,
    ``x = (s_t, s_next, a_prev, a^0_t, ..., a^{j-1}_t)``.

    Parameters
    ----------
    model : InverseModel
    j : int
    """
    gate, law, out = model.chain_columns(j)
    _, means, cov = (v.detach().double().cpu() for v in model.level_mixture())
    level = GaussianMixture.from_parameters(model.gmm.weights.detach().double().cpu(), means,
                                            cov)
    columns, center = level.condition(law, [out], gate_idx=gate).query_columns()
    # y = a x + b: the inputs' latent map, then each level a^i_t standardized by (loc, scale)
    loc, scale = (v.detach().double().cpu().numpy() for v in model.level_scale())
    n_in = len(model.INPUTS)
    n = n_in + j
    a_lat, b_lat = model.affine_parameters()
    a = np.zeros((n_in + model.d_a, n))
    a[:n_in, :n_in] = a_lat[:n_in, :n_in]
    b = np.concatenate([b_lat[:n_in], -loc[n_in:] / scale[n_in:]])
    for i in range(j):
        a[n_in + i, n_in + i] = 1.0 / scale[n_in + i]
    columns = columns.reexpress(a[law], b[law] - center)
    columns.values *= scale[out]
    columns.values[0] += loc[out]
    return columns


def _padded(columns: QueryColumns, m: int) -> QueryColumns:
    """``columns`` (one value per component) with ``m - 1`` zero values after it."""
    k = columns.n_components
    values = np.zeros((columns.values.shape[0], k, m))
    values[:, :, 0] = columns.values
    return QueryColumns(columns.log_terms, columns.peaks, values.reshape(-1, k * m), m,
                        columns.exact)


class _FastPath:
    """Float64 numpy snapshot of a mixer's models for :meth:`MosaicMixer.step`.

    Attributes
    ----------
    x : ndarray, shape (2 d_s + d_a,)
        The query buffer; ``s_t``, ``middle`` and ``a_prev`` are views into it.
    forward, inverse : CompiledQuery
        The forward models' joint log-densities (groups 0..K-1) and, for
        ``responsibility="conditional"``, their inputs' marginals (groups K..2K-1); each
        inverse model's GMR (group j: module j).
    """

    def __init__(self, mixer, floor: float) -> None:
        modules = list(mixer.internal_models)
        self.n_modules = len(modules)
        self.d_s, self.d_a = ds, _ = modules[0].d_s, modules[0].d_a
        self.conditional = mixer.responsibility == "conditional"
        features = QuadraticFeatures(2 * self.d_s + self.d_a)
        pairs = [forward_columns(m.forward_model) for m in modules]
        groups = [p[0] for p in pairs] + ([p[1] for p in pairs] if self.conditional else [])
        self.forward = CompiledQuery(groups, features)
        inverses = [m.inverse_model for m in modules]
        #: a module with inputs="chain" has its channel 0 in ``inverse`` (its other values
        #: zero) and its channel j >= 1 in ``chain[j - 1]``: one query per channel for all
        #: the chaining modules (``chained``, group i: the i-th of them), each at its own
        #: (x, a^0_t, ..., a^{j-1}_t); None when no module chains
        chained = [i for i, m in enumerate(inverses) if m.inputs == "chain"]
        self.chained = slice(None) if len(chained) == self.n_modules else np.array(chained)
        n = 2 * self.d_s + self.d_a
        chain_columns = ({j: [chain_query_columns(inverses[i], j) for i in chained]
                          for j in range(1, self.d_a)} if chained and self.d_a > 1 else {})
        self.chain = ([CompiledQuery(chain_columns[j],
                                     QuadraticFeatures(n + j, rows=len(chained), shared=n))
                       for j in range(1, self.d_a)] if chain_columns else None)
        inverse_groups = [_padded(chain_query_columns(m, 0), self.d_a)
                          if m.inputs == "chain" else inverse_columns(m) for m in inverses]
        self.inverse = CompiledQuery(inverse_groups, features)
        self.x = features.x
        self.s_t, self.middle, self.a_prev = self.x[:ds], self.x[ds:2 * ds], self.x[2 * ds:]
        self.s_next = np.zeros(ds)                             # a given s_next_desired
        # reference increments (L, K, d_s), each held at its last value
        lengths = [m.reference.shape[0] for m in modules]
        increments = np.zeros((max(max(lengths), 1), self.n_modules, ds))
        for j, m in enumerate(modules):
            inc = m.reference_increments.detach().double().cpu().numpy()
            if inc.size:
                increments[:inc.shape[0], j] = inc
                increments[inc.shape[0]:, j] = inc[-1]
            else:
                increments[:, j] = np.nan  # only used when s_next_desired is None
        self.increments = increments
        #: for d_s = 1: step n's increments as Python floats (K of them)
        self.increment_lists = increments[:, :, 0].tolist() if ds == 1 else None
        if ds == 1:   # (angles, increments) as Python lists, for interp_float
            self.progress = [tuple(v.detach().double().cpu().tolist() for v in m.progress_table)
                             for m in modules]
        else:   # nearest reference sample: its states (M, d_s) and increments (M, d_s)
            self.progress = [(m.reference[:, :ds].detach().double().cpu().numpy(),
                              m.reference_increments.detach().double().cpu().numpy())
                             for m in modules]
        #: the compiled step (``csrc/online_step.cpp``) over the same columns, or None where
        #: the C++ kernel is not available (the numpy path below is then used)
        self.kernel = _compiled_step(self, groups, inverse_groups, chained, chain_columns, floor)

    def log_likelihoods(self) -> list[float]:
        """Per-module log-likelihoods (K floats), joint (eq. 13) or conditional, at the
        forward query in :attr:`x`."""
        self.forward.evaluate()
        logs = self.forward.log_sums()
        if not self.conditional:
            return logs
        k = self.n_modules
        return [j - m for j, m in zip(logs[:k], logs[k:])]

    def action(self, responsibilities: np.ndarray) -> np.ndarray:
        """The blend of the inverse models' GMR commands (eqs. 10, 12, 14) at the inverse
        query in :attr:`x`, shape (d_a,), a new array.

        Parameters
        ----------
        responsibilities : ndarray, shape (K,)
        """
        if self.chain is not None:
            return np.dot(responsibilities, self.commands())
        self.inverse.evaluate()
        return self.inverse.blend(responsibilities)

    def commands(self) -> np.ndarray:
        """Each inverse model's GMR command (K, d_a) at the inverse query in :attr:`x`."""
        self.inverse.evaluate()
        if self.chain is None:
            return self.inverse.group_means()
        out = self.inverse.group_means()
        rows = self.chained
        for j, query in enumerate(self.chain, start=1):
            query.features.shared_x[:] = self.x
            query.x[:] = out[rows, :j]
            query.evaluate()
            out[rows, j] = query.group_means()[:, 0]
        return out

    def command_at(self, x: np.ndarray) -> np.ndarray:
        """:meth:`commands` for the inverse query ``x = (s_t, s_next, a_prev)``, shape (n,)."""
        self.x[:] = x
        return self.commands()


# ------------------------------------------------------------------ the compiled step

_STEP_EXT = None
_STEP_EXT_TRIED = False

#: the compiled step's code for each ``desired``: 0 reads s_next from its buffer (given, or
#: ``constant``'s, written by the mixer), 1 the time-indexed reference, 2 the reference where
#: the state has got to
DESIRED_CODES = {"given": 0, "constant": 0, "reference": 1, "progress": 2}


def step_extension():
    """The compiled step's module, or None (a build failure warns once)."""
    global _STEP_EXT, _STEP_EXT_TRIED
    if not _STEP_EXT_TRIED:
        _STEP_EXT_TRIED = True
        try:
            from torchmosaic._ext import STEP, load_extension

            _STEP_EXT = load_extension(STEP)
        except Exception as exc:  # noqa: BLE001 - any build problem means: fall back
            import warnings

            warnings.warn(f"torchmosaic: the C++ online step could not be built ({exc}); "
                          "MosaicMixer.step uses its numpy path, which is slower but gives "
                          "the same values", RuntimeWarning, stacklevel=3)
            _STEP_EXT = None
    return _STEP_EXT


def _kernel_query(ext, groups: list[QueryColumns]):
    """``groups`` (over the same variables and number of values) as the kernel's dense
    arrays: log terms, then values, every group's columns side by side."""
    m = groups[0].n_values
    matrix = np.concatenate([g.log_terms for g in groups] + [g.values for g in groups], axis=1)
    sizes = [g.n_components for g in groups]
    offsets = np.cumsum([0] + sizes).astype(np.int64)
    index, whiten, shift, peak = [], [], [], []
    for g, off in zip(groups, offsets):
        if g.exact is not None:
            index.append(g.exact[0] + off)
            whiten.append(g.exact[1])
            shift.append(g.exact[2])
            peak.append(g.peaks[g.exact[0]])
    if index:
        index, whiten = np.concatenate(index), np.concatenate(whiten)
        shift, peak = np.concatenate(shift), np.concatenate(peak)
    else:                     # none: the kernel reads no whitening
        index, whiten, shift, peak = np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0)
    return ext.Query(np.ascontiguousarray(matrix), offsets, m, index.astype(np.int64),
                     np.ascontiguousarray(whiten), np.ascontiguousarray(shift),
                     np.ascontiguousarray(peak))


def _compiled_step(fast: _FastPath, forward_groups, inverse_groups, chained, chain_columns,
                   floor: float):
    """The C++ step over the snapshot's columns, reading and writing ``fast.x`` (and
    ``fast.s_next``) in place; None without the extension."""
    ext = step_extension()
    if ext is None:
        return None
    kernel = ext.Step(fast.n_modules, fast.d_s, fast.d_a, float(floor), fast.x, fast.s_next)
    kernel.set_forward(_kernel_query(ext, forward_groups), fast.conditional)
    if len(chained) == fast.n_modules and fast.d_a > 1:   # channel 0 alone, not padded
        inverse_groups = [QueryColumns(g.log_terms, g.peaks, g.values[:, ::fast.d_a], 1, g.exact)
                          for g in inverse_groups]
    kernel.set_inverse(_kernel_query(ext, inverse_groups))
    for j, columns in chain_columns.items():
        for module, column in zip(chained, columns):
            kernel.set_chain(module, j, _kernel_query(ext, [column]))
    kernel.set_reference(np.ascontiguousarray(fast.increments))
    for module, (x, f) in enumerate(fast.progress):
        kernel.set_progress(module, np.ascontiguousarray(x, dtype=np.float64),
                            np.ascontiguousarray(f, dtype=np.float64))
    return kernel
