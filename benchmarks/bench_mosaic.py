"""Benchmark of the MOSAIC mixer and of the learning half.

1. Online ``MosaicMixer.step`` with 3 modules of 25, 40 and 15 Gaussians (the paper's
   sizes; forward models over 4 features, inverse models over 6): 3 forward likelihoods,
   3 inverse GMRs (``inputs="chain"``, the default: per module the first action channel,
   then the second given it; the second channel of all 3 modules in one query), the filter
   and the mix. Peer, in the same run and interleaved with it
   (rounds that time each in turn; medians, so that both see the same machine load): one
   single-point ``predict`` of the ``gmr`` package on the 40-Gaussian inverse model
   (4 inputs -> 2 outputs). Target (issue 19): a full step >= 300x faster than that call.
   The step runs in compiled code (``csrc/online_step.cpp``) where it is built; a row gives
   the numpy path that stands in elsewhere.
   The same for other state/action dimensions (``d_s = d_a = 2``; ``d_s = 3``, ``d_a = 6``):
   forward models over ``2 d_s + d_a`` features, inverse models over ``2 d_s + 2 d_a``, the
   peer the 40-Gaussian inverse model's gmr predict (``2 d_s + d_a`` inputs -> ``d_a``).
2. The learning half of ``python -m torchmosaic.train +exp=b4`` stage by stage
   (``--learning``), with scikit-learn's BIC loop over the same candidates on the largest
   module's forward data as the peer of the model stage.

Usage::

    python benchmarks/bench_mosaic.py              # step only
    python benchmarks/bench_mosaic.py --learning   # plus the learning half (minutes)
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from torchmosaic.gmm import GaussianMixture
from torchmosaic.mosaic import ForwardModel, InternalModel, InverseModel, MosaicMixer

SIZES = (25, 40, 15)


def random_gmm(k: int, d: int, rng: np.random.Generator) -> GaussianMixture:
    weights = rng.random(k) + 0.1
    weights /= weights.sum()
    means = rng.normal(size=(k, d))
    a = rng.normal(size=(k, d, d)) * 0.3
    cov = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(d)
    return GaussianMixture.from_parameters(torch.from_numpy(weights), torch.from_numpy(means),
                                           torch.from_numpy(cov))


def build_mixer(rng, d_s: int = 1, d_a: int = 2, inputs: str = "chain") -> MosaicMixer:
    modules = []
    nf, ni = 2 * d_s + d_a, 2 * d_s + 2 * d_a
    for k in SIZES:
        fwd = ForwardModel(random_gmm(k, nf, rng), loc=torch.zeros(nf), scale=torch.ones(nf),
                           d_s=d_s)
        inv = InverseModel(random_gmm(k, ni, rng), loc=torch.zeros(ni), scale=torch.ones(ni),
                           d_s=d_s, inputs=inputs)
        reference = torch.from_numpy(np.cumsum(rng.random((200, d_s + d_a)) * 0.01, 0))
        modules.append(InternalModel(fwd, inv, reference))
    # the app's default filter (MixerConfig's default)
    return MosaicMixer(modules, smoothing=0.95, filter_domain="log_likelihood",
                       desired="reference")


def interleaved(calls: dict, rounds: int = 9) -> dict:
    """Median seconds per call of each ``name: (fn, n)``, over ``rounds`` rounds that each
    time every function in turn (``n`` calls each), so that all see the same load."""
    samples = {name: [] for name in calls}
    for _ in range(rounds):
        for name, (fn, n) in calls.items():
            start = time.perf_counter()
            for _ in range(n):
                fn()
            samples[name].append((time.perf_counter() - start) / n)
    return {name: statistics.median(v) for name, v in samples.items()}


def bench_step() -> list[tuple[str, float]]:
    from gmr import GMM

    rng = np.random.default_rng(0)
    mixer = build_mixer(rng)
    queries = rng.normal(size=(1000, 4))
    mixer.reset()
    state = {"i": 0}

    def one_step():
        i = state["i"] = (state["i"] + 1) % 1000
        q = queries[i]
        mixer.step(q[0], q[1], (q[2], q[3]))

    def one_step_tensor_inputs():
        i = state["i"] = (state["i"] + 1) % 1000
        mixer.step(tq[i, 0], tq[i, 1], tq[i, 2:])

    tq = torch.from_numpy(queries)
    paper_filter = mixer.with_options(filter_domain="responsibility", smoothing=0.8)
    paper_filter.reset()

    def one_step_paper_filter():
        i = state["i"] = (state["i"] + 1) % 1000
        q = queries[i]
        paper_filter.step(q[0], q[1], (q[2], q[3]))

    progress = mixer.with_options(desired="progress")  # the app's default s*_{t+1}
    progress.reset()

    def one_step_progress():
        i = state["i"] = (state["i"] + 1) % 1000
        q = queries[i]
        progress.step(q[0], q[1], (q[2], q[3]))

    # the same models under inputs="state_gate" (one inverse query, no chain)
    gated = build_mixer(np.random.default_rng(0), inputs="state_gate")
    gated.reset()

    def one_step_state_gate():
        i = state["i"] = (state["i"] + 1) % 1000
        q = queries[i]
        gated.step(q[0], q[1], (q[2], q[3]))

    # the numpy path, which steps where the C++ step cannot be built (TORCHMOSAIC_NO_EXT=1)
    numpy_path = build_mixer(np.random.default_rng(0))
    numpy_path.reset()
    compiled = numpy_path._fast.kernel is not None
    numpy_path._fast.kernel = None

    def one_step_numpy():
        i = state["i"] = (state["i"] + 1) % 1000
        q = queries[i]
        numpy_path.step(q[0], q[1], (q[2], q[3]))

    # the batched torch path for a single time step, for comparison
    s = torch.zeros(1, 1, dtype=torch.float64)
    a = torch.zeros(1, 1, 2, dtype=torch.float64)

    def torch_forward():
        with torch.no_grad():
            mixer(s, s, a, s)

    # peer: one single-point gmr predict on the 40-Gaussian inverse model
    inverse = mixer.internal_models[1].inverse_model.gmm
    ref = GMM(n_components=40, priors=inverse.weights.detach().numpy(),
              means=inverse.means.detach().numpy(),
              covariances=inverse.covariances.detach().numpy())
    x_in = queries[:1]
    times = interleaved({"step": (one_step, 2000), "tensor": (one_step_tensor_inputs, 2000),
                         "paper": (one_step_paper_filter, 2000),
                         "progress": (one_step_progress, 2000),
                         "state_gate": (one_step_state_gate, 2000),
                         "numpy": (one_step_numpy, 2000),
                         "batched": (torch_forward, 20),
                         "gmr": (lambda: ref.predict(np.arange(4), x_in), 20)})
    step, step_tensor, step_paper, step_progress, step_gated, step_numpy, batched, gmr_time = (
        times[k] for k in ("step", "tensor", "paper", "progress", "state_gate", "numpy",
                           "batched", "gmr"))
    if not compiled:
        print("the C++ online step is not built here (TORCHMOSAIC_NO_EXT or no compiler): "
              "every step() row below is the numpy path")
    rows = [
        ("step() floats in (3 modules: 25/40/15 Gaussians)", step),
        ("step() floats in, the numpy path (no C++ step)", step_numpy),
        ("step() floats in, inverse_inputs=state_gate (no chain)", step_gated),
        ("step() tensor inputs", step_tensor),
        ("step() floats in, filter on the responsibilities", step_paper),
        ("step() floats in, desired=progress (the app's default)", step_progress),
        ("forward() batched torch path, one step", batched),
        ("peer: gmr GMM.predict, 1 point, K=40, 4 -> 2", gmr_time),
    ]
    print(f"\n{'online step':58s} {'time':>12s} {'gmr / this':>11s}")
    for name, seconds in rows:
        print(f"{name:58s} {seconds * 1e6:10.1f} us {gmr_time / seconds:10.1f}x")
    ratio = gmr_time / step
    print(f"target: step >= 300x faster than one gmr predict -> {ratio:.0f}x "
          f"({'met' if ratio >= 300 else 'NOT met'})")
    return rows


def _bench_dims_row(d_s: int, d_a: int) -> tuple[float, float, float, int]:
    """Seconds per step, per staleness check and per gmr predict, and the length of phi."""
    from gmr import GMM

    rng = np.random.default_rng(d_s * 10 + d_a)
    mixer = build_mixer(rng, d_s, d_a)
    mixer.reset()
    n_in = 2 * d_s + d_a
    inputs = rng.normal(size=(1000, n_in))
    state = {"i": 0}

    def one_step():
        i = state["i"] = (state["i"] + 1) % 1000
        q = inputs[i]
        if d_s == 1:
            mixer.step(q[0], q[1], q[2:])
        else:
            mixer.step(q[:d_s], q[d_s:2 * d_s], q[2 * d_s:])

    inverse = mixer.internal_models[1].inverse_model.gmm
    ref = GMM(n_components=40, priors=inverse.weights.detach().numpy(),
              means=inverse.means.detach().numpy(),
              covariances=inverse.covariances.detach().numpy())
    x_in = inputs[:1]
    times = interleaved({"step": (one_step, 1000), "check": (mixer._current_fast_path, 1000),
                         "gmr": (lambda: ref.predict(np.arange(n_in), x_in), 10)})
    return times["step"], times["check"], times["gmr"], mixer._fast.forward.features.phi.size


def bench_dims() -> list[tuple[int, int, float, float]]:
    """step() against one gmr predict for several (d_s, d_a), 3 modules of 25/40/15."""
    results = []
    print(f"\n{'d_s':>3s} {'d_a':>3s} {'phi':>4s} {'step (us)':>10s} {'check (us)':>10s} "
          f"{'gmr (ms)':>9s} {'gmr / step':>10s}")
    for d_s, d_a in ((1, 2), (2, 2), (3, 6)):
        step, check, gmr_time, features = _bench_dims_row(d_s, d_a)
        print(f"{d_s:3d} {d_a:3d} {features:4d} {step * 1e6:10.1f} {check * 1e6:10.1f} "
              f"{gmr_time * 1e3:9.2f} {gmr_time / step:9.0f}x")
        results.append((d_s, d_a, step, gmr_time))
    worst = min(g / s for _, _, s, g in results)
    print(f"target: step >= 300x faster than one gmr predict in every row -> worst {worst:.0f}x "
          f"({'met' if worst >= 300 else 'NOT met'})")
    return results


def bench_learning() -> None:
    from hydra import compose, initialize_config_dir

    import torchmosaic.train  # noqa: F401  (schemas)
    from torchmosaic.config import Config, validate
    from torchmosaic.tasks import learn_from_config as learn

    conf = str(Path(__file__).resolve().parent.parent / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=["+exp=b4", "robot.evaluate=false"])
    validate(cfg)
    from omegaconf import OmegaConf

    plain = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), cfg))
    start = time.perf_counter()
    result = learn(plain, progress=False)
    total = time.perf_counter() - start
    print(f"\n{'learning half (+exp=b4, default config)':40s} {'seconds':>9s}")
    for name, seconds in result.stage_seconds.items():
        print(f"{name:40s} {seconds:9.2f}")
    print(f"{'total':40s} {total:9.2f}")
    print(f"modules: {result.clustering.n_clusters}, components: "
          f"{[(f['n_components']['forward'], f['n_components']['inverse']) for f in result.module_fits]}"
          f", held-out RMSE: {result.heldout['rmse']}")
    # peer of the model stage: scikit-learn's BIC loop on the largest module's forward data
    from sklearn.mixture import GaussianMixture as SkGMM

    from torchmosaic.mosaic import fit_forward_model

    labels = result.clustering.labels
    largest = int(torch.bincount(labels).argmax())
    members = [i for i in result.train_indices if int(labels[i]) == largest]
    data = result.demos.forward_data(members)
    candidates = list(plain.model.forward_candidates)
    start = time.perf_counter()
    model, _ = fit_forward_model(data, candidates, max_iter=plain.model.max_iter,
                                 tol=plain.model.tol, reg_covar=plain.model.reg_covar)
    ours = time.perf_counter() - start
    z = ((model.latent(data) - model.loc) / model.scale).numpy()
    start = time.perf_counter()
    sk_bic = {k: SkGMM(k, covariance_type="full", max_iter=plain.model.max_iter,
                       tol=plain.model.tol, reg_covar=plain.model.reg_covar,
                       random_state=0).fit(z).bic(z) for k in candidates}
    peer = time.perf_counter() - start
    print(f"\nBIC sweep K={candidates} on {data.shape[0]} forward rows (largest module)")
    print(f"{'ours (batched EM)':30s} {ours:8.2f} s   K={model.n_components}")
    print(f"{'scikit-learn loop':30s} {peer:8.2f} s   K={min(sk_bic, key=sk_bic.get)}"
          f"   ratio {peer / ours:.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learning", action="store_true", help="also time the learning half")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bench_step()
    bench_dims()
    if args.learning:
        torch.set_num_threads(2)
        bench_learning()


if __name__ == "__main__":
    main()
