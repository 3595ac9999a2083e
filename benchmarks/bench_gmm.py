"""Benchmark torchmosaic.gmm against scikit-learn (EM, BIC sweep) and gmr (regression).

Workload (issue 2): N=12,000 points in D=4 drawn from a 40-component mixture; K=40; float64;
CPU. The selection sweeps try K = 1..60 (issue 11): plain BIC, and the held-out criterion
with 3 folds (each K fitted on two thirds of the rows and scored on the rest, against the
same loop of scikit-learn fits). The grouped sweep (issue 19) is held-out selection with
``groups`` only: 40 segments of 200 rows (N=8,000, D=4) from a known 5-component mixture,
K = 1..30, 5 grouped folds, against scikit-learn's ``GridSearchCV(GaussianMixture,
cv=GroupKFold(5))`` scored by held-out log-likelihood (``GaussianMixture.score``), once with
every candidate fitted (``patience=None``, the same fits) and once with the default early
stop. Every timing is the best of ``--repeats`` runs, the peer measured in the same process
on the same data.

    python benchmarks/bench_gmm.py            # full workload (the sklearn sweeps take ~2 min)
    python benchmarks/bench_gmm.py --quick    # small smoke run
    python benchmarks/bench_gmm.py --only grouped   # the grouped held-out sweep alone
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch
from gmr import GMM
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture as SkGaussianMixture
from threadpoolctl import threadpool_limits

from torchmosaic.gmm import GaussianMixture, select_n_components


def make_data(n: int, d: int, k: int, seed: int = 0) -> np.ndarray:
    """n points from a random k-component full-covariance mixture in d dimensions."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-10, 10, size=(k, d))
    a = rng.normal(size=(k, d, d)) * rng.uniform(0.2, 1.0, size=(k, 1, 1))
    covs = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(d)
    weights = rng.dirichlet(np.full(k, 5.0))
    labels = rng.choice(k, size=n, p=weights)
    chol = np.linalg.cholesky(covs)
    z = rng.normal(size=(n, d, 1))
    return means[labels] + (chol[labels] @ z)[..., 0]


def initial_parameters(x: np.ndarray, k: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    means = x[rng.choice(len(x), size=k, replace=False)]
    covs = np.repeat(np.diag(x.var(0) / k ** (2 / x.shape[1]))[None], k, 0)
    weights = np.full(k, 1.0 / k)
    return weights, means, covs


def paired(ours, peer, repeats: int, inner: int = 1, peer_inner: int | None = None):
    """Best times of ``ours`` and ``peer``, measured alternately so that both see the same
    machine load (the cores are shared). Returns (t_ours, out_ours, t_peer, out_peer)."""
    t_a = t_b = float("inf")
    out_a = out_b = None
    for _ in range(repeats):
        t, out_a = best_time(ours, 1, inner)
        t_a = min(t_a, t)
        t, out_b = best_time(peer, 1, inner if peer_inner is None else peer_inner)
        t_b = min(t_b, t)
    return t_a, out_a, t_b, out_b


def best_time(fn, repeats: int, inner: int = 1) -> tuple[float, object]:
    """Best wall time of ``repeats`` runs of ``inner`` calls, per call, and the last result."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best, out


def fmt(seconds: float) -> str:
    if seconds >= 1:
        return f"{seconds:.3f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds * 1e6:.1f} us"


def grouped_sweep_rows(args) -> list[tuple]:
    """Rows of the grouped held-out sweep (issue 19): ours with every candidate and with
    the default early stop, each against GridSearchCV with GroupKFold(5) (the same fits)."""
    from sklearn.model_selection import GridSearchCV, GroupKFold

    n_segments, length, sweep = (10, 100, range(1, 9)) if args.quick else (40, 200, range(1, 31))
    xg = make_data(n_segments * length, 4, 5, seed=1)
    segments = np.arange(len(xg)) // length
    xgt = torch.from_numpy(xg)
    options = {"criterion": "heldout", "groups": segments, "tol": 1e-3, "max_iter": 100}

    def peer():
        search = GridSearchCV(SkGaussianMixture(covariance_type="full", tol=1e-3,
                                                max_iter=100, random_state=0),
                              {"n_components": list(sweep)}, cv=GroupKFold(5))
        return search.fit(xg, groups=segments)

    label = f"held-out, {n_segments} groups, K={sweep.start}..{sweep.stop - 1}"
    peer_name = "sklearn GridSearchCV GroupKFold(5)"
    t_full, (best, scores), t_sk, search = paired(
        lambda: select_n_components(xgt, sweep, patience=None, **options), peer,
        args.sweep_repeats)
    sk_k = search.best_params_["n_components"]
    # the early stop right after, against the same peer time (the peer fits every K)
    t_early, (best_e, scores_e) = best_time(
        lambda: select_n_components(xgt, sweep, **options), args.sweep_repeats)

    def note(model, got: dict) -> str:
        k = model.n_components   # our score (-2 held-out log-lik) at our K and at the peer's
        at_peer = f", {got[sk_k]:.1f} at K {sk_k}" if sk_k in got and sk_k != k else ""
        return (f"best K {k} ({len(got)} K fitted; score {got[k]:.1f}{at_peer}) vs K {sk_k} "
                f"(true 5)")

    return [(f"{label}, every K", t_full, t_sk, peer_name, note(best, scores)),
            (f"{label}, early stop", t_early, t_sk, peer_name, note(best_e, scores_e))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweep-repeats", type=int, default=1,
                        help="repeats of the (slow) BIC sweeps")
    parser.add_argument("--threads", type=int, default=1,
                        help="threads for torch and for numpy's BLAS alike (default 1: the "
                             "machine's cores are shared, and oversubscribed threads make "
                             "timings erratic)")
    parser.add_argument("--only", default="em,sweep,heldout,grouped,query,batch",
                        help="comma-separated subset of em,sweep,heldout,grouped,query,batch")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=ConvergenceWarning)
    torch.set_grad_enabled(False)
    torch.set_num_threads(args.threads)
    threadpool_limits(args.threads)
    only = set(args.only.split(","))

    if args.quick:
        n, d, k_true, k, n_iter, sweep, n_batch = 2000, 4, 10, 10, 20, range(1, 13), 1000
    else:
        n, d, k_true, k, n_iter, sweep, n_batch = 12000, 4, 40, 40, 100, range(1, 61), 10000
    x = make_data(n, d, k_true)
    xt = torch.from_numpy(x)
    w0, m0, c0 = initial_parameters(x, k)
    rows = []
    print(f"workload: N={n}, D={d}, {k_true}-component truth, K={k}, float64, CPU, "
          f"torch threads={torch.get_num_threads()}")

    # 1. fixed EM iterations from identical parameters
    def ours_em():
        g = GaussianMixture.from_parameters(torch.from_numpy(w0), torch.from_numpy(m0),
                                            torch.from_numpy(c0))
        return g.fit(xt, init="params", max_iter=n_iter, tol=0.0)

    def sk_em():
        return SkGaussianMixture(k, covariance_type="full", tol=0.0, max_iter=n_iter,
                                 weights_init=w0, means_init=m0,
                                 precisions_init=np.linalg.inv(c0)).fit(x)

    if "em" in only:
        t_ours, g, t_sk, sk = paired(ours_em, sk_em, args.repeats)
        rel = abs(g.lower_bound_ - sk.lower_bound_) / abs(sk.lower_bound_)
        rows.append((f"{n_iter} EM iterations (K={k})", t_ours, t_sk, "scikit-learn",
                     f"loglik rel diff {rel:.1e}" + (" ok" if rel <= 1e-6 else " FAIL")))
    else:
        g = ours_em()

    # 2. BIC sweep
    def ours_sweep():
        return select_n_components(xt, sweep, tol=1e-3, max_iter=100)

    def sk_sweep():
        scores = {}
        for kk in sweep:
            m = SkGaussianMixture(kk, covariance_type="full", tol=1e-3, max_iter=100,
                                  random_state=0).fit(x)
            scores[kk] = m.bic(x)
        return scores

    if "sweep" in only:
        t_ours_s, (best, scores), t_sk_s, sk_scores = paired(ours_sweep, sk_sweep,
                                                             args.sweep_repeats)
        ours_best = min(scores.values())
        sk_best_k = min(sk_scores, key=sk_scores.get)
        rows.append((f"BIC sweep K={sweep.start}..{sweep.stop - 1}", t_ours_s, t_sk_s,
                     "scikit-learn",
                     f"best K {best.n_components} (BIC {ours_best:.1f}) vs K {sk_best_k} "
                     f"(BIC {sk_scores[sk_best_k]:.1f}): "
                     + ("no worse" if ours_best <= sk_scores[sk_best_k]
                        + 1e-6 * abs(sk_scores[sk_best_k]) else "WORSE")))

    # 2b. held-out selection, 3 folds of contiguous thirds
    folds = np.arange(n) * 3 // n

    def ours_heldout():
        return select_n_components(xt, sweep, criterion="heldout", folds=folds, tol=1e-3,
                                   max_iter=100)

    def sk_heldout():
        scores = dict.fromkeys(sweep, 0.0)
        for v in range(3):
            train, test = x[folds != v], x[folds == v]
            for kk in sweep:
                m = SkGaussianMixture(kk, covariance_type="full", tol=1e-3, max_iter=100,
                                      random_state=0).fit(train)
                scores[kk] += -2.0 * m.score_samples(test).sum()
        best_k = min(scores, key=scores.get)
        SkGaussianMixture(best_k, covariance_type="full", tol=1e-3, max_iter=100,
                          random_state=0).fit(x)
        return scores

    if "heldout" in only:
        t_ours_h, (best_h, scores_h), t_sk_h, sk_h = paired(ours_heldout, sk_heldout,
                                                            args.sweep_repeats)
        sk_k = min(sk_h, key=sk_h.get)
        rows.append((f"held-out sweep K={sweep.start}..{sweep.stop - 1}, 3 folds", t_ours_h,
                     t_sk_h, "scikit-learn",
                     f"best K {best_h.n_components} (score {scores_h[best_h.n_components]:.1f})"
                     f" vs K {sk_k} ({sk_h[sk_k]:.1f})"))

    # 2c. held-out selection with groups only: 5 grouped folds, against GridSearchCV
    if "grouped" in only:
        rows.extend(grouped_sweep_rows(args))

    # 3./4. regression 3 -> 1 with the fitted K-component model
    peer = GMM(n_components=k, priors=g.weights.numpy(), means=g.means.numpy(),
               covariances=g.covariances.numpy())
    in_idx, out_idx = [0, 1, 2], [3]
    regression = g.condition(in_idx, out_idx)
    query = xt[:1, :3].clone()
    regression(query)  # precompute
    if "query" in only:
        inner = 200 if args.quick else 2000
        # .mean: the number gmr's predict returns (the single query makes its tensors lazily)
        t_ours_q, r, t_gmr_q, p = paired(lambda: regression(query).mean,
                                         lambda: peer.predict(in_idx, x[:1, :3]),
                                         args.repeats * 2, inner, max(inner // 100, 5))
        err = float(np.abs(r.numpy() - p).max() / np.abs(p).max())
        rows.append(("one GMR query (3->1)", t_ours_q, t_gmr_q, "gmr predict",
                     f"mean rel diff {err:.1e}"))
    if "batch" in only:
        batch = xt[:n_batch, :3].clone()
        t_ours_b, rb, t_gmr_b, pb = paired(lambda: regression(batch),
                                           lambda: peer.predict(in_idx, x[:n_batch, :3]),
                                           args.repeats * 2)
        err_b = float(np.abs(rb.mean.numpy() - pb).max() / np.abs(pb).max())
        rows.append((f"{n_batch} GMR queries (3->1)", t_ours_b, t_gmr_b, "gmr predict",
                     f"mean rel diff {err_b:.1e}"))

    print()
    print(f"| {'task':<28} | {'torchmosaic':>12} | {'peer':>12} | {'speed-up':>8} | peer | check")
    print(f"|{'-' * 30}|{'-' * 14}|{'-' * 14}|{'-' * 10}|------|------")
    for name, ours, theirs, peer_name, note in rows:
        print(f"| {name:<28} | {fmt(ours):>12} | {fmt(theirs):>12} | {theirs / ours:>7.1f}x "
              f"| {peer_name} | {note}")


if __name__ == "__main__":
    main()
