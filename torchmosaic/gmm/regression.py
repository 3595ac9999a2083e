"""Gaussian mixture regression (GMR, eqs. 6-12): the conditional mixture p(x_out | x_in).

`GaussianMixtureRegression` conditions a `GaussianMixture` on some of its features. Every
query goes through one set of query-independent terms (`_precompute`); the batched torch
path (`_block`) and the single query (`_single_query`: the same coefficients compiled into a
:class:`~torchmosaic.gmm.quadratic.CompiledQuery`, because per-op overhead dominates one
query) both read them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.modules import module as _nn_module

from torchmosaic.gmm._validation import _as_tensor, _check_data, _check_indices
from torchmosaic.gmm.density import (
    _chunk_rows,
    expansion_is_inexact,
    log_normalizer,
    precision_factors,
    quadratic_coefficients,
    whitened_log_prob,
)
from torchmosaic.gmm.quadratic import CompiledQuery, QueryColumns

if TYPE_CHECKING:
    from torchmosaic.gmm.mixture import GaussianMixture

def conditional_terms(cov: Tensor, in_idx, out_idx):
    """The parameters of each component's conditional, eqs. 7-9 (the one owner of them).

    Parameters
    ----------
    cov : Tensor, shape (K, D, D)
        Component covariances.
    in_idx, out_idx : sequence of int or LongTensor
        The conditioning features ``q`` and the predicted features ``s``.

    Returns
    -------
    cov_qq : Tensor, shape (K, Din, Din)
        Eq. 7.
    factors : tuple of Tensor
        :func:`~torchmosaic.gmm.density.precision_factors` of ``cov_qq``: its Cholesky
        factor, the factor's inverse and ``cov_qq^{-1}``.
    gain : Tensor, shape (K, Dout, Din)
        ``Sigma_sq Sigma_qq^{-1}``, eq. 8's regression matrix.
    cond_cov : Tensor, shape (K, Dout, Dout)
        Eq. 9, symmetrized.
    """
    ins = torch.as_tensor(in_idx, device=cov.device)
    outs = torch.as_tensor(out_idx, device=cov.device)
    cov_qq = cov[:, ins][:, :, ins]  # eq. 7, (K, Din, Din)
    cov_sq = cov[:, outs][:, :, ins]  # (K, Dout, Din)
    cov_ss = cov[:, outs][:, :, outs]  # (K, Dout, Dout)
    factors = precision_factors(cov_qq)  # (L, L^-1, Sigma_qq^-1)
    gain = torch.cholesky_solve(cov_sq.mT, factors[0]).mT  # (K, Dout, Din)
    cond_cov = cov_ss - gain @ cov_sq.mT  # eq. 9
    return cov_qq, factors, gain, 0.5 * (cond_cov + cond_cov.mT)


def _module_hooks_active() -> bool:
    """Whether any global nn.Module hook is registered (torch keeps them module-level)."""
    m = _nn_module
    return bool(m._global_forward_hooks or m._global_forward_pre_hooks
                or m._global_backward_hooks or m._global_backward_pre_hooks)


class ConditionalMixture:
    """The conditional mixture p(x_out | x_in) for N queries, returned by
    `GaussianMixtureRegression`.

    Attributes
    ----------
    The per-query attributes have no leading N for a single 1-D query.

    weights : Tensor, shape (N, K)
        beta_n(q), eq. 12.
    means : Tensor, shape (N, K, Dout)
        Conditional component means, eq. 8.
    covariances : Tensor, shape (K, Dout, Dout)
        Conditional component covariances, eq. 9 (independent of the query).
    mean : Tensor, shape (N, Dout)
        Mixture mean, eq. 10.
    covariance : Tensor, shape (N, Dout, Dout)
        "total": the exact covariance of the conditional mixture (law of total variance,
        sum beta (Sigma_k + (m_k - m)(m_k - m)^T)); "paper": eq. 11, sum beta^2 Sigma_k.
    """

    __slots__ = ("weights", "means", "covariances", "mean", "covariance")

    def __init__(self, weights, means, covariances, mean, covariance):
        self.weights = weights
        self.means = means
        self.covariances = covariances
        self.mean = mean
        self.covariance = covariance

    def __iter__(self):
        return iter((self.mean, self.covariance))

    def __repr__(self) -> str:
        k = self.weights.shape[-1]
        n = "" if self.weights.dim() == 1 else f"N={self.weights.shape[0]}, "
        return f"ConditionalMixture({n}K={k}, Dout={self.mean.shape[-1]})"


class _CompiledConditional(ConditionalMixture):
    """A single query's `ConditionalMixture` from the compiled path. Its per-query tensors
    are made from the numpy results when first read: one ``torch.from_numpy`` costs about as
    much as a small numpy operation, and most callers read one or two of the four."""

    __slots__ = ("_values",)

    def __init__(self, weights, means, covariances, mean, covariance):
        self._values = [weights, means, mean, covariance]
        ConditionalMixture.covariances.__set__(self, covariances)


def _lazy_tensor(index: int, name: str) -> property:
    def get(self) -> Tensor:
        value = self._values[index]
        if type(value) is np.ndarray:
            value = self._values[index] = torch.from_numpy(value)
        return value

    def put(self, value) -> None:
        self._values[index] = value

    return property(get, put, doc=f"See `ConditionalMixture.{name}`.")


for _index, _name in enumerate(("weights", "means", "mean", "covariance")):
    setattr(_CompiledConditional, _name, _lazy_tensor(_index, _name))


class GaussianMixtureRegression(nn.Module):
    """Gaussian mixture regression (GMR, eqs. 6-12) of ``out_idx`` features given ``in_idx``.

    Built by `GaussianMixture.condition`. Everything that does not depend on the query (the
    Cholesky factors of Sigma_qq, the regression matrices Sigma_sq Sigma_qq^-1 and the
    conditional covariances, eq. 9) is computed once and cached until the parent's parameters
    change. When gradients are needed (autograd enabled and the parent's parameters require
    grad), it is recomputed from the parent in the graph so the result is differentiable in
    both the query and the parent's parameters. Call under ``torch.no_grad()`` (or with the
    parent's parameters frozen) for the cached fast path.

    Parameters
    ----------
    gmm : GaussianMixture
    in_idx, out_idx : sequence of int
        Disjoint feature indices of the inputs q and the outputs.
    covariance : {"total", "paper"}
        Which mixture covariance `forward` reports (see `ConditionalMixture`).
    gate_idx : sequence of int, optional
        Features, a subset of ``in_idx``, that the weights beta (eq. 12) are computed from:
        ``beta_k ∝ p_k N(q_gate | mu_gate,k, Sigma_gate,k)``, the marginal of the gate
        features. Each component's conditional mean (eq. 8) still uses every input. None
        (the default) is eq. 12, the gate being all of ``in_idx``. A gate that leaves out
        inputs is a mixture of local linear experts chosen by the gate features alone: an
        input outside the data moves the answer along the chosen experts' linear laws
        instead of handing it to whichever component lies nearest in that input.
    """

    def __init__(self, gmm: GaussianMixture, in_idx, out_idx, *, covariance: str = "total",
                 gate_idx=None):
        super().__init__()
        if covariance not in ("total", "paper"):
            raise ValueError(f"covariance={covariance!r} is not known: use 'total' (law of total "
                             f"variance) or 'paper' (eq. 11).")
        gmm._check_fitted("GaussianMixtureRegression")
        ins, outs = _check_indices(in_idx, out_idx, gmm.n_features)
        self.gmm = gmm
        self.in_idx = ins
        self.out_idx = outs
        self.covariance_mode = covariance
        self.gate_idx = None
        if gate_idx is not None:
            gate = [int(i) for i in gate_idx]
            unknown = sorted(set(gate) - set(ins))
            if not gate or unknown or len(set(gate)) != len(gate):
                raise ValueError(f"gate_idx={list(gate_idx)} must be distinct features among "
                                 f"in_idx={ins}" + (f"; {unknown} are not" if unknown else ""))
            if sorted(gate) != sorted(ins):
                self.gate_idx = gate
        #: positions of the gate features in the query (all of them for eq. 12)
        self._gate = list(range(len(ins))) if self.gate_idx is None else [
            ins.index(i) for i in self.gate_idx]
        self._single_shape = (1, len(ins))
        self._sizes = (gmm.n_components, len(ins), len(outs))
        self._cache: dict | None = None
        self._cache_key = None

    @property
    def n_inputs(self) -> int:
        return len(self.in_idx)

    @property
    def n_outputs(self) -> int:
        return len(self.out_idx)

    def extra_repr(self) -> str:
        gate = "" if self.gate_idx is None else f", gate_idx={self.gate_idx}"
        return (f"in_idx={self.in_idx}, out_idx={self.out_idx}, "
                f"covariance={self.covariance_mode!r}{gate}")

    def _precompute(self) -> dict:
        """Query-independent terms from the parent's current parameters (differentiable).

        In coordinates shifted by ``c`` (the mixture's mean input, which keeps the products
        small) the log of ``p_n N(q | mu_q,n, Sigma_qq,n)`` (eq. 12) is a quadratic and the
        conditional means (eq. 8) are affine in q. A batch of queries therefore needs two
        GEMMs: ``q @ W + b`` for the linear parts of both, and the packed products
        ``q_i q_j (i <= j)`` against the quadratic coefficients. Components whose expansion
        could lose more than ~1e-9 to cancellation (far from ``c`` relative to their width)
        are listed in ``exact`` and evaluated from differences ``q - mu_q,n`` instead.
        """
        gmm = self.gmm
        dev = gmm.raw_means.device
        ins = torch.as_tensor(self.in_idx, device=dev)
        outs = torch.as_tensor(self.out_idx, device=dev)
        cov = gmm.covariances  # (K, D, D)
        mu = gmm.means
        k, din, dout = gmm.n_components, len(self.in_idx), len(self.out_idx)
        cov_qq, (chol_qq, inv_chol, prec), regression, cond_cov = conditional_terms(cov, ins, outs)
        mu_q, mu_s = mu[:, ins], mu[:, outs]
        gate = torch.as_tensor(self._gate, device=dev)
        mu_gate = mu_q
        if self.gate_idx is not None:  # eq. 12 on the gate's marginal: its own factors
            chol_qq, inv_chol, prec_gate = precision_factors(cov_qq[:, gate][:, :, gate])
            # the gate's precision inside the query's (zero on the other inputs)
            embed = torch.eye(din, dtype=prec.dtype, device=dev)[gate]     # (G, Din)
            prec = embed.T @ prec_gate @ embed                             # (K, Din, Din)
            mu_gate = mu_q[:, gate]
        log_norm = log_normalizer(gmm.log_weights, chol_qq)  # (K,)
        center = gmm.weights.detach() @ mu_q.detach()  # (Din,)
        shifted = mu_q - center  # (K, Din)
        rows, cols = torch.triu_indices(din, din, device=dev)
        # log of eq. 12's numerator against the features [1, q, q_i q_j]: (1 + Din + P, K)
        beta_coef = quadratic_coefficients(log_norm, shifted, prec, rows, cols)
        reg_t = regression.mT  # (K, Din, Dout)
        with torch.no_grad():
            exact = expansion_is_inexact(shifted, cov_qq.diagonal(dim1=-2, dim2=-1),
                                         prec).nonzero()[:, 0]
        # eq. 8 against [1, q - center]: (1 + Din, K*Dout)
        means_coef = torch.cat([(mu_s - (shifted.unsqueeze(1) @ reg_t).squeeze(1))
                                .reshape(1, k * dout),
                                reg_t.permute(1, 0, 2).reshape(din, k * dout)], 0)
        return {"center": center, "beta_coef": beta_coef, "means_coef": means_coef,
                "rows": rows, "cols": cols, "exact": exact, "gate": gate,
                "mu_q": mu_gate, "inv_chol": inv_chol, "log_norm": log_norm,
                "cond_cov": cond_cov, "cond_cov_flat": cond_cov.reshape(k, dout * dout)}

    def _raw(self) -> tuple[Tensor, Tensor, Tensor]:
        # plain dict lookups: nn.Module.__getattr__ costs ~0.5 us a call on the hot path
        params = self._modules["gmm"]._parameters
        return params["raw_logits"], params["raw_means"], params["raw_scale_tril"]

    def _key(self, raw: tuple[Tensor, Tensor, Tensor]):
        a, b, c = raw  # a dtype or device change moves the data, so data_ptr covers it
        return (a._version, b._version, c._version, a.data_ptr(), b.data_ptr(), c.data_ptr())

    def _cached(self, raw: tuple[Tensor, Tensor, Tensor] | None = None) -> dict:
        key = self._key(self._raw() if raw is None else raw)
        if self._cache is None or self._cache_key != key:
            with torch.no_grad():
                terms = self._precompute()
            if terms["center"].device.type == "cpu":
                columns, center = _query_columns(terms, self._gate)
                query = CompiledQuery([columns])
                terms["np"] = {"query": query, "query_row": query.x[None], "center": center,
                               "cond_cov_flat": terms["cond_cov_flat"].double().numpy(),
                               "dtype": terms["center"].numpy().dtype}
            self._cache, self._cache_key = terms, key
        return self._cache

    def query_columns(self) -> tuple[QueryColumns, np.ndarray]:
        """The compiled single query's coefficients (float64), from the current parameters.

        Returns
        -------
        columns : QueryColumns
            Against ``phi(q - center)``: eq. 12's log numerators and eq. 8's K * Dout means.
        center : ndarray, shape (Din,)
        """
        return _query_columns(self._cached(), self._gate)

    def forward(self, x_in) -> ConditionalMixture:
        """Condition on N queries.

        Parameters
        ----------
        x_in : Tensor, shape (N, Din) or (Din,)
            Query points q (eq. 6: the features listed in ``in_idx``, in that order). A 1-D
            ``x_in`` is one query (as gmr's ``condition``), and the leading N is then dropped
            from every per-query result.

        Returns
        -------
        ConditionalMixture
            weights (N, K), means (N, K, Dout), covariances (K, Dout, Dout), mean (N, Dout),
            covariance (N, Dout, Dout).
        """
        raw = self._raw()
        p = raw[1]
        grad = torch.is_grad_enabled()
        needs_graph = grad and (raw[0].requires_grad or p.requires_grad or raw[2].requires_grad)
        if (not needs_graph and type(x_in) is Tensor and x_in.shape == self._single_shape
                and x_in.is_cpu and p.is_cpu and x_in.dtype == p.dtype
                and not (grad and x_in.requires_grad)):
            result = self._single_query(x_in, raw)
            if result is not None:
                return result
        x = _as_tensor(x_in, p.dtype, p.device, "x_in")
        if x.dim() == 1 and x.shape[0] == self.n_inputs:  # one query as a flat array
            one = self.forward(x.unsqueeze(0))
            return ConditionalMixture(one.weights[0], one.means[0], one.covariances,
                                      one.mean[0], one.covariance[0])
        if x.dim() != 2 or x.shape[-1] != self.n_inputs:
            raise ValueError(f"x_in must have shape (N, Din) = (N, {self.n_inputs}) for "
                             f"in_idx={self.in_idx}; got {tuple(x.shape)}.")
        _check_data(x, self.n_inputs, "x_in")
        terms = self._precompute() if needs_graph else self._cached()
        return self._evaluate(x, terms)

    def _evaluate(self, x: Tensor, t: dict) -> ConditionalMixture:
        n = x.shape[0]
        k, din, dout = self._sizes
        # in place where no graph is recorded, and in row blocks that stay in cache
        inplace = not (torch.is_grad_enabled() and (x.requires_grad or t["log_norm"].requires_grad))
        if not inplace:
            beta, means, mean, cov = self._block(x, t, None, None)
            return ConditionalMixture(beta, means, t["cond_cov"], mean, cov)
        beta = torch.empty(n, k, dtype=x.dtype, device=x.device)
        means = torch.empty(n, k, dout, dtype=x.dtype, device=x.device)
        mean = torch.empty(n, dout, dtype=x.dtype, device=x.device)
        cov = torch.empty(n, dout, dout, dtype=x.dtype, device=x.device)
        step = _chunk_rows(n, 4 * k * (1 + dout))
        for start in range(0, n, step):
            stop = min(n, start + step)
            _, _, mean[start:stop], cov[start:stop] = self._block(
                x[start:stop], t, beta[start:stop], means[start:stop])
        return ConditionalMixture(beta, means, t["cond_cov"], mean, cov)

    def _block(self, x: Tensor, t: dict, beta_out: Tensor | None, means_out: Tensor | None
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Eqs. 8-12 for the queries x (M, Din); writes into beta_out (M, K) and means_out
        (M, K, Dout) (and works in place) when they are given."""
        n = x.shape[0]
        k, din, dout = self._sizes
        inplace = beta_out is not None
        xc = x - t["center"]  # (M, Din)
        feats = torch.cat([torch.ones_like(xc[:, :1]), xc, xc[:, t["rows"]] * xc[:, t["cols"]]],
                          1)  # (M, 1 + Din + Din(Din+1)/2)
        if inplace:
            log_beta = torch.mm(feats, t["beta_coef"], out=beta_out)  # log of eq. 12 numerator
            means = torch.mm(feats[:, :1 + din], t["means_coef"],
                             out=means_out.view(n, k * dout)).view(n, k, dout)  # eq. 8
        else:
            log_beta = feats @ t["beta_coef"]  # (M, K)
            means = (feats[:, :1 + din] @ t["means_coef"]).view(n, k, dout)  # eq. 8
        exact = t["exact"]
        if exact.numel():
            values = whitened_log_prob(x[:, t["gate"]], t["mu_q"][exact], t["inv_chol"][exact],
                                       t["log_norm"][exact])  # (M, R)
            log_beta = (log_beta.index_copy_(1, exact, values) if inplace
                        else log_beta.index_copy(1, exact, values))
        top = log_beta.detach().amax(-1, keepdim=True)
        floor = math.log(torch.finfo(x.dtype).tiny) + 1.0  # exp is slow on underflow
        if inplace:
            beta = log_beta.sub_(top).clamp_min_(floor).exp_()
            beta = beta.div_(beta.sum(-1, keepdim=True))  # eq. 12, (M, K)
        else:
            beta = (log_beta - top).clamp_min(floor).exp()
            beta = beta / beta.sum(-1, keepdim=True)  # eq. 12, (M, K)
        if dout == 1:
            mean = (beta * means.squeeze(-1)).sum(-1, keepdim=True)  # eq. 10, (M, 1)
        else:
            mean = torch.bmm(beta.unsqueeze(1), means).squeeze(1)  # eq. 10, (M, Dout)
        if self.covariance_mode == "paper":
            cov = (beta.square() @ t["cond_cov_flat"]).view(n, dout, dout)  # eq. 11
        else:
            # law of total variance: sum_k beta_k (Sigma_k + (m_k - m)(m_k - m)^T)
            dev = means - mean.unsqueeze(1)  # (M, K, Dout)
            within = (beta @ t["cond_cov_flat"]).view(n, dout, dout)
            if dout == 1 and inplace:
                spread = dev.squeeze(-1).square_().mul_(beta).sum(-1).view(n, 1, 1)
            elif dout == 1:
                spread = (dev.squeeze(-1).square() * beta).sum(-1).view(n, 1, 1)
            else:
                spread = torch.bmm((dev * beta.unsqueeze(-1)).mT, dev)
            cov = within.add_(spread) if inplace else within + spread
        return beta, means, mean, cov

    def __call__(self, *args, **kwargs):
        # nn.Module.__call__ costs a few microseconds of hook bookkeeping, a tenth of a single
        # query's time; go straight to forward when no hook of any kind is registered
        if (self._forward_hooks or self._forward_pre_hooks or self._backward_hooks
                or self._backward_pre_hooks or _module_hooks_active()):
            return super().__call__(*args, **kwargs)
        return self.forward(*args, **kwargs)

    def _single_query(self, x_in: Tensor, raw) -> ConditionalMixture | None:
        """The same computation for one CPU query, by the compiled query (one product
        ``phi(q - center) @ [eq. 12 | eq. 8]`` in numpy). Returns None (use the general path)
        when the query is not finite or too large to square."""
        c = self._cached(raw)["np"]
        query = c["query"]
        k, din, dout = self._sizes
        u = query.x
        np.subtract((x_in.detach() if x_in.requires_grad else x_in).numpy(), c["center"],
                    out=c["query_row"])  # (1, Din) into u
        if not math.isfinite(np.dot(u, u)):
            return None
        values = query.evaluate()
        beta = query.weights()  # eq. 12
        means = values.copy()  # eq. 8, (K, Dout) (the query's buffer is reused)
        mean = np.dot(beta, means)  # eq. 10, (Dout,)
        flat_cov = c["cond_cov_flat"]
        if self.covariance_mode == "paper":
            cov = np.dot(beta * beta, flat_cov)  # eq. 11
        else:
            dev = means - mean
            if dout == 1:
                cov = np.dot(beta, flat_cov + dev * dev)
            else:
                cov = np.dot(beta, flat_cov) + np.dot(dev.T * beta, dev).reshape(-1)
        if c["dtype"] != np.float64:
            beta, means, mean, cov = (v.astype(c["dtype"]) for v in (beta, means, mean, cov))
        return _CompiledConditional(beta.reshape(1, k), means.reshape(1, k, dout),
                                    self._cache["cond_cov"], mean.reshape(1, dout),
                                    cov.reshape(1, dout, dout))


def _query_columns(terms: dict, gate: list[int]) -> tuple[QueryColumns, np.ndarray]:
    """`GaussianMixtureRegression.query_columns` from the precomputed terms (float64 numpy)."""
    arrays = {name: terms[name].detach().double().cpu().numpy()
              for name in ("center", "beta_coef", "means_coef", "exact", "mu_q", "inv_chol",
                           "log_norm")}
    center = arrays["center"]
    beta = arrays["beta_coef"]  # (F, K) against [1, u, u_i u_j], u = q - center
    means = np.zeros((beta.shape[0], arrays["means_coef"].shape[1]))
    means[:arrays["means_coef"].shape[0]] = arrays["means_coef"]  # affine: [1, u] rows only
    n_values = means.shape[1] // beta.shape[1]
    exact = None
    index = arrays["exact"].astype(np.intp)
    if index.size:  # L^-1 (q_gate - mu) = L^-1 E u + L^-1 (center_gate - mu)
        inv_chol = arrays["inv_chol"][index]  # (R, G, G)
        embed = np.eye(center.shape[0])[gate]  # (G, Din)
        shift = np.einsum("rgh,rh->rg", inv_chol, center[gate] - arrays["mu_q"][index])
        exact = (index, inv_chol @ embed, shift)
    return QueryColumns(beta, arrays["log_norm"], means, n_values, exact), center
