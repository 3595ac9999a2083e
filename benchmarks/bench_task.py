"""README's Task example, timed: the modules and the single baseline of a new task.

README's "Using it from Python" fits a task with 3 state channels and 6 action channels
(``Task("push", ("x", "y", "z"), ("fx", "fy", "fz", "mx", "my", "mz"))``) with the default
``ModelConfig()``. This script builds such a data set, 20 episodes of 90 steps from two
strategies on one plant (10 episodes each, the labels known), and times exactly README's
calls: ``fit_modules(episodes, labels, task, ModelConfig())`` for the modules, and the
same call with ``single=True`` for the single-GMM baseline. It prints the seconds of each,
the number of Gaussians chosen and the held-out fits per model, and, with ``--profile``,
the functions where the time goes.

    python benchmarks/bench_task.py                 # README's example, defaults
    python benchmarks/bench_task.py --progress      # with the progress bars
    python benchmarks/bench_task.py --profile 25    # and the 25 costliest functions
    python benchmarks/bench_task.py --overrides selection_patience=None   # a full sweep
"""

from __future__ import annotations

import argparse
import ast
import cProfile
import dataclasses
import io
import pstats
import time
import warnings

import numpy as np
import torch

from torchmosaic import Task
from torchmosaic.config import ModelConfig
from torchmosaic.pipeline import fit_modules

TASK = Task("push", ("x", "y", "z"), ("fx", "fy", "fz", "mx", "my", "mz"))


def push_episodes(n: int = 20, steps: int = 90, seed: int = 0):
    """``n`` episodes of ``steps`` samples, 3-D state and 6-D action, two strategies.

    The actions drift toward +1 or -1 on every channel (strategy ``i % 2``) with noise; the
    state integrates them through a fixed 3 x 6 gain, ``s_t = s_{t-1} + 0.05 G a_{t-1}``
    plus noise. Returns ``(episodes, labels)``.
    """
    rng = np.random.default_rng(seed)
    gain = np.eye(3, 6) + 0.3 * np.random.default_rng(99).normal(size=(3, 6))
    episodes, labels = [], []
    for i in range(n):
        target = 1.0 if i % 2 == 0 else -1.0
        a = np.zeros((steps, 6))
        s = np.zeros((steps, 3))
        a[0] = 0.1 * rng.normal(size=6)
        for t in range(1, steps):
            a[t] = a[t - 1] + 0.1 * (target - a[t - 1]) + 0.02 * rng.normal(size=6)
            s[t] = s[t - 1] + 0.05 * gain @ a[t - 1] + 0.002 * rng.normal(size=3)
        episodes.append((torch.from_numpy(s), torch.from_numpy(a)))
        labels.append(i % 2)
    return episodes, torch.tensor(labels)


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        out[key] = ast.literal_eval(value)
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=90)
    parser.add_argument("--progress", action="store_true", help="show the progress bars")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="print the N functions with the most cumulative time")
    parser.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE",
                        help="ModelConfig fields, e.g. selection_patience=None")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*did not converge.*")
    episodes, labels = push_episodes(args.episodes, args.steps)
    model = dataclasses.replace(ModelConfig(), **_overrides(args.overrides))
    print(f"README's Task example: {args.episodes} episodes x {args.steps} steps, d_s=3, d_a=6, "
          f"2 strategies; ModelConfig() {args.overrides or ''}; torch threads "
          f"{torch.get_num_threads()}")
    profiler = cProfile.Profile() if args.profile else None
    seconds, fits = {}, {}
    for name, single in (("modules", False), ("single", True)):
        if profiler is not None:
            profiler.enable()
        start = time.perf_counter()
        _, fits[name] = fit_modules(episodes, labels, TASK, model, single=single,
                                         progress=args.progress)
        seconds[name] = time.perf_counter() - start
        if profiler is not None:
            profiler.disable()
    print("\n| fit | seconds | Gaussians (forward/inverse) | candidates scored |")
    print("|---|---|---|---|")
    for name in ("modules", "single"):
        ks = ", ".join(f"{f['n_components']['forward']}/{f['n_components']['inverse']}"
                       for f in fits[name])
        scored = ", ".join(f"{len(f['bic']['forward'])}/{len(f['bic']['inverse'])}"
                           for f in fits[name])
        print(f"| {name} | {seconds[name]:.1f} | {ks} | {scored} |")
    print(f"| total | {sum(seconds.values()):.1f} | | |")
    if profiler is not None:
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(args.profile)
        print(text.getvalue())
    return {"seconds": seconds, "fits": fits}


if __name__ == "__main__":
    main()
