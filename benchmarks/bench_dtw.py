"""Benchmark torchmosaic.dtw against tslearn, pysdtw and dtaidistance in the same process.

Workload (issue 3): 84 series (the paper's count) of 3 features with random lengths 150-250,
float64, all 3,570 pairs i <= j, gamma = 0.1, CPU.

    python benchmarks/bench_dtw.py            # full run (peers + ours + scaling to N=500)
    python benchmarks/bench_dtw.py --quick    # skip the N=500 scaling run
    python benchmarks/bench_dtw.py --growth   # module discovery at 84, 336, 1,000, 2,000 series

``--growth`` (issue 19) runs module discovery as the pipeline does (default pairwise matrix:
path-normalized soft-DTW divergence, gamma 0.1; then threshold=auto, Algorithm 1 and the
dendrogram's linkage) on series drawn from 6 warped prototypes (3 channels, 150-250
samples), one fresh subprocess per size, and prints each step's wall time and the
subprocess's peak RSS (``resource.getrusage``) over its RSS after the imports.

Peak memory is the increase of the process's peak RSS (VmHWM, reset through
/proc/self/clear_refs before each measurement) over the RSS before it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import time
import warnings

import numpy as np
import torch

# the package exports a function named dtw, which shadows the submodule attribute
tdtw = importlib.import_module("torchmosaic.dtw")



def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


CPU_TIMES = {}


def measure(fn, repeat: int = 1):
    """(best wall time in s, peak RSS increase in MiB, last result); the CPU time (all
    threads) of the best run is kept in CPU_TIMES[fn]."""
    best, peak, out = float("inf"), 0.0, None
    for _ in range(repeat):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass
        base = _rss_kib("VmRSS:")
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if wall < best:
            best, CPU_TIMES["last"] = wall, cpu
        peak = max(peak, (_rss_kib("VmHWM:") - base) / 1024)
    return best, peak, out


def make_series(n, seed=0, lo=150, hi=250, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    lengths = torch.randint(lo, hi + 1, (n,), generator=gen)
    return [torch.randn(int(t), 3, generator=gen, dtype=dtype).cumsum(0) * 0.1
            for t in lengths]


def n_cells(series, include_diagonal=True):
    lens = np.array([len(s) for s in series], dtype=np.float64)
    total = np.outer(lens, lens)
    k = 0 if include_diagonal else 1
    return float(np.triu(total, k).sum())


def row(name, ours, peer, peer_name, cells=None, mem=None, cpu=None, peer_cpu=None):
    ratio = f"{peer / ours:7.1f}x" if peer else "     - "
    ns = f"{ours / cells * 1e9:6.2f}" if cells else "   -  "
    peer_s = f"{peer:8.3f}" if peer else "     -  "
    mem_s = f"{mem:7.1f}" if mem is not None else "    -  "
    cpu_s = f"{cpu:6.2f}/{peer_cpu:6.2f}" if cpu is not None and peer_cpu else "      -      "
    print(f"{name:<46s} {ours:8.3f} {peer_s} {ratio}  {ns}  {mem_s}  {cpu_s}  {peer_name}")


def forward_backward(series, gamma, dtype):
    """Gradient of the sum of all pair values (i <= j) with respect to every series."""
    padded, lengths = torch.nn.utils.rnn.pad_sequence(series, batch_first=True), None
    lengths = torch.tensor([len(s) for s in series])
    iu, ju = torch.triu_indices(len(series), len(series))
    leaf = padded.to(dtype).requires_grad_(True)
    value = tdtw.soft_dtw(leaf[iu], leaf[ju], gamma=gamma, x_lengths=lengths[iu],
                          y_lengths=lengths[ju]).sum()
    value.backward()
    return value.detach(), leaf.grad


def prototype_series(n, seed=0, lo=150, hi=250, n_prototypes=6):
    """n series of 3 channels, lengths lo..hi: random time warps of n_prototypes shapes."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 400)
    protos = [np.stack([np.sin(2 * np.pi * (1 + k) * t + k), np.cos(np.pi * (k + 1) * t),
                        t ** (k + 1) * 2 - 1], axis=1) for k in range(n_prototypes)]
    out = []
    for i in range(n):
        proto = protos[i % n_prototypes]
        length = int(rng.integers(lo, hi + 1))
        steps = rng.gamma(4.0, size=length)
        warp = np.concatenate([[0.0], np.cumsum(steps)[:-1]]) / steps[:-1].sum()
        idx = warp * (len(t) - 1)
        warped = np.stack([np.interp(idx, np.arange(len(t)), proto[:, d]) for d in range(3)], 1)
        out.append(torch.tensor(warped + 0.05 * rng.normal(size=warped.shape)))
    return out


def _discovery_child(n: int) -> None:
    """One size, in this (fresh) process: prints one JSON line."""
    import resource

    from torchmosaic.cluster import agglomerative, threshold_auto

    series = prototype_series(n)
    tdtw.pairwise(series[:2])            # the kernel loaded (built) before measuring
    base = _rss_kib("VmRSS:")
    peak = lambda: (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    t0 = time.perf_counter()
    distances = tdtw.pairwise(series)
    t_pairwise, m_pairwise = time.perf_counter() - t0, peak()
    t0 = time.perf_counter()
    auto = threshold_auto(distances)
    t_auto = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = agglomerative(distances, auto.threshold)
    t_alg1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    result.to_linkage()
    t_tree = time.perf_counter() - t0
    print(json.dumps({"n": n, "pairwise": t_pairwise, "pairwise_mib": m_pairwise,
                      "auto": t_auto, "algorithm1": t_alg1, "tree": t_tree, "peak_mib": peak(),
                      "clusters": result.n_clusters, "passes": result.n_passes}))


def growth(sizes) -> None:
    print(f"module discovery growth (issue 19): torch threads {torch.get_num_threads()}, "
          f"cpus {os.cpu_count()}, load {os.getloadavg()[0]:.1f}; one subprocess per size")
    print(f"{'N':>5s} {'pairs':>9s} {'pairwise s':>10s} {'us/pair':>7s} {'auto s':>7s} "
          f"{'alg.1 s':>7s} {'tree s':>7s} {'total s':>8s} {'peak MiB':>8s} {'clusters':>8s}")
    for n in sizes:
        run = subprocess.run([sys.executable, __file__, "--discovery-child", str(n)],
                             capture_output=True, text=True, check=True)
        r = json.loads(run.stdout.strip().splitlines()[-1])
        pairs = n * (n + 1) // 2
        total = r["pairwise"] + r["auto"] + r["algorithm1"] + r["tree"]
        print(f"{n:5d} {pairs:9d} {r['pairwise']:10.2f} {r['pairwise'] / pairs * 1e6:7.1f} "
              f"{r['auto']:7.2f} {r['algorithm1']:7.2f} {r['tree']:7.2f} {total:8.2f} "
              f"{r['peak_mib']:8.0f} {r['clusters']:8d}", flush=True)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="skip the N=500 scaling run")
    parser.add_argument("--n", type=int, default=84)
    parser.add_argument("--growth", type=int, nargs="*", metavar="N",
                        help="module discovery at these sizes (default 84 336 1000 2000)")
    parser.add_argument("--discovery-child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.discovery_child:
        return _discovery_child(args.discovery_child)
    if args.growth is not None:
        return growth(args.growth or [84, 336, 1000, 2000])
    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    gamma = 0.1
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"cpus {os.cpu_count()}, C++ kernel: {tdtw.kernel_available()}")
    series = make_series(args.n)
    numpy_series = [s.numpy() for s in series]
    cells = n_cells(series)
    pairs = args.n * (args.n + 1) // 2
    print(f"workload: {args.n} series, D=3, lengths 150-250, {pairs} pairs (i <= j), "
          f"{cells / 1e6:.1f} M DP cells, gamma={gamma}\n")
    print("wall times (best of runs); ns/cell = our wall time per DP cell; cpu = CPU seconds "
          "of all threads, ours/peer (robust to other load on the machine)")
    print(f"{'measurement':<46s} {'ours s':>8s} {'peer s':>8s} {'ratio':>8s}  "
          f"{'ns/cell':>6s}  {'peakMiB':>7s}  {'cpu ours/peer':>13s}  peer")

    # ---- soft-DTW forward vs tslearn cdist_soft_dtw
    from tslearn.metrics import cdist_soft_dtw
    from tslearn.utils import to_time_series_dataset

    dataset = to_time_series_dataset(numpy_series)
    cdist_soft_dtw(dataset[:2], gamma=gamma)  # numba warm-up
    t_ts, _, ref = measure(lambda: cdist_soft_dtw(dataset, gamma=gamma))
    c_ts = CPU_TIMES["last"]
    for dtype in (torch.float64, torch.float32):
        ser = [s.to(dtype) for s in series]
        tdtw.pairwise(ser[:2], method="soft", normalize=None)  # build / warm-up
        t, mem, out = measure(lambda ser=ser: tdtw.pairwise(ser, method="soft",
                                                             normalize=None), repeat=3)
        err = float(np.max(np.abs(out.double().numpy() - ref) / np.abs(ref)))
        row(f"soft-DTW pairwise fwd {str(dtype)[6:]} (rel.err {err:.1e})", t, t_ts,
            "tslearn cdist_soft_dtw f64", cells, mem, CPU_TIMES["last"], c_ts)
    t, mem, _ = measure(lambda: tdtw.pairwise(series), repeat=3)
    row("default pairwise (divergence, path-normalised)", t, t_ts,
        "tslearn cdist_soft_dtw f64", cells, mem, CPU_TIMES["last"], c_ts)

    # ---- forward + backward vs pysdtw (equal length 200, as pysdtw's CPU path needs)
    eq = [torch.randn(200, 3, dtype=torch.float64).cumsum(0) * 0.1 for _ in range(args.n)]
    eq_cells = n_cells(eq)
    try:
        import pysdtw

        sdtw = pysdtw.SoftDTW(gamma=gamma, use_cuda=False)
        padded = torch.stack(eq)
        iu, ju = torch.triu_indices(args.n, args.n)

        def pysdtw_fb():
            leaf = padded.clone().requires_grad_(True)
            sdtw(leaf[iu], leaf[ju]).sum().backward()
            return leaf.grad

        warm = padded[:2].clone().requires_grad_(True)
        sdtw(warm, warm.detach()).sum().backward()  # numba warm-up, forward and backward
        t_py, _, g_py = measure(pysdtw_fb)
        c_py = CPU_TIMES["last"]
        peer_name = "pysdtw CPU fwd+bwd f64 (len 200)"
    except ImportError:
        t_py, g_py, c_py, peer_name = None, None, None, "pysdtw not installed"
    for dtype in (torch.float64, torch.float32):
        forward_backward(eq[:2], gamma, dtype)
        t, mem, (_, grad) = measure(lambda dtype=dtype: forward_backward(eq, gamma, dtype),
                                    repeat=2)
        err = ""
        if g_py is not None:
            rel = (grad.double() - g_py).abs().max() / g_py.abs().max()
            err = f" (grad err {float(rel):.1e})"
        row(f"soft-DTW fwd+bwd {str(dtype)[6:]}{err}", t, t_py, peer_name, 2 * eq_cells, mem,
            CPU_TIMES["last"], c_py)
    # the same on the variable-length workload (no peer handles it directly)
    t, mem, _ = measure(lambda: forward_backward(series, gamma, torch.float64))
    row("soft-DTW fwd+bwd f64, lengths 150-250", t, None, "(no variable-length peer run)",
        2 * cells, mem)

    # ---- exact DTW vs dtaidistance
    from dtaidistance import dtw_ndim

    dtw_ndim.distance_matrix_fast(numpy_series[:3])
    t_dd, _, ref_dd = measure(lambda: dtw_ndim.distance_matrix_fast(numpy_series,
                                                                   parallel=True))
    c_dd = CPU_TIMES["last"]
    t, mem, out = measure(lambda: tdtw.pairwise(series, method="dtw", normalize=None),
                          repeat=3)
    iu = np.triu_indices(args.n, 1)
    err = float(np.max(np.abs(out.numpy()[iu] - ref_dd[iu])))
    row(f"exact DTW pairwise f64 (abs.err {err:.0e})", t, t_dd,
        "dtaidistance dtw_ndim.distance_matrix_fast", n_cells(series, False), mem,
        CPU_TIMES["last"], c_dd)

    # ---- pure-torch fallback (reference implementation)
    few = series[:12]
    t_ref, _, _ = measure(lambda: tdtw.pairwise(few, method="soft", normalize=None,
                                                backend="torch"))
    c_ref = CPU_TIMES["last"]
    t_cpp, _, _ = measure(lambda: tdtw.pairwise(few, method="soft", normalize=None), repeat=3)
    row("C++ kernel vs our pure-torch path, 12 series", t_cpp, t_ref,
        "torchmosaic backend='torch'", n_cells(few), None, CPU_TIMES["last"], c_ref)

    # ---- pure-torch gradients in float32 (issue 12: the DP now accumulates in float64)
    gen = torch.Generator().manual_seed(3)
    long_x = torch.randn(1, 1000, 10, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    long_y = torch.randn(1, 1000, 10, generator=gen, dtype=torch.float64).cumsum(1) * 0.1

    def pair_grad(dtype, backend, normalize=None, gamma=1e-2):
        leaf = long_x.to(dtype).clone().requires_grad_(True)
        tdtw.soft_dtw(leaf, long_y.to(dtype), gamma=gamma, backend=backend,
                      normalize=normalize).sum().backward()
        return leaf.grad.double()

    for normalize in (None, "path"):
        ref = pair_grad(torch.float64, "torch", normalize)
        t_ref, _, _ = measure(lambda n=normalize: pair_grad(torch.float64, "torch", n))
        c_ref = CPU_TIMES["last"]
        t, mem, grad = measure(lambda n=normalize: pair_grad(torch.float32, "torch", n),
                               repeat=2)
        rel = float((grad - ref).abs().max() / ref.abs().max())
        row(f"1000x10 pair f32 torch fwd+bwd{' path' if normalize else ''} (err {rel:.0e})",
            t, t_ref, "our backend='torch' in float64 (gamma 1e-2)", 1e6 * 2, mem,
            CPU_TIMES["last"], c_ref)

    # ---- scaling
    if not args.quick:
        print("\nscaling (ours, soft-DTW pairwise forward, float64):")
        for n in (84, 168, 336, 500):
            ser = make_series(n, seed=1)
            t, mem, _ = measure(lambda ser=ser: tdtw.pairwise(ser, method="soft",
                                                               normalize=None))
            c = n_cells(ser)
            print(f"  N={n:4d}: {n * (n + 1) // 2:7d} pairs, {t:7.2f} s wall, "
                  f"{CPU_TIMES['last']:7.2f} s cpu, {t / c * 1e9:5.2f} ns/cell, "
                  f"peak +{mem:.0f} MiB")


if __name__ == "__main__":
    main()
