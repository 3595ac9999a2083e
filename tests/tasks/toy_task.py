"""A third task, written as a user would write one (docs/tasks.md): pushing a cart on a spring.

The state is the cart's position and velocity ``(x, v)``, the action the pushing force
``f`` (d_s = 2, d_a = 1). The demonstrator holds the cart at a target against the spring:
``f = k x* + K_p (x* - x) - K_d v`` with the spring's own stiffness ``k``. Two springs (soft,
``k = 2``; stiff, ``k = 12``) are the two setups, so the modules to find are two: the same
rule with the force level of each spring. Each setup has 6 episodes of 90 steps at 50 Hz, the
last one of each held out.
"""

from __future__ import annotations

import torch

from torchmosaic.pipeline import EpisodeSet
from torchmosaic.task import Task
from torchmosaic.tasks import TaskPlugin

SPRINGS = {"soft": 2.0, "stiff": 12.0}
DT = 0.02
STEPS = 90
EPISODES = 6


def demonstrate(k: float, target: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One episode on a spring of stiffness ``k``: states (T, 2), actions (T, 1)."""
    g = torch.Generator().manual_seed(seed)
    x, v = 0.0, 0.0
    states, actions = [], []
    for _ in range(STEPS):
        f = k * target + 6.0 * (target - x) - 1.5 * v + 0.02 * float(torch.randn(1, generator=g))
        states.append((x, v))
        actions.append((f,))
        a = f - k * x - 1.0 * v                    # unit mass, the spring and some damping
        v = v + a * DT
        x = x + v * DT
    return (torch.tensor(states, dtype=torch.float64),
            torch.tensor(actions, dtype=torch.float64))


class CartTask(TaskPlugin):
    name = "cart"
    task = Task("cart", ("x", "v"), ("force",), ("m", "m/s"), ("N",), (0.2, 0.5, 2.0))

    def load(self, cfg, *, progress: bool = False) -> EpisodeSet:
        episodes, names, groups = [], [], []
        for g, (spring, k) in enumerate(SPRINGS.items()):
            for i in range(EPISODES):
                episodes.append(demonstrate(k, 0.3 + 0.04 * i, seed=100 * g + i))
                names.append(f"{spring} {i}")
                groups.append(g)
        heldout = [i for i in range(len(episodes)) if i % EPISODES == EPISODES - 1]
        train = [i for i in range(len(episodes)) if i not in heldout]
        return EpisodeSet(episodes=episodes, train=train, heldout=heldout, names=names,
                          labels=[n.split()[0] for n in names],
                          groups=torch.as_tensor(groups),
                          group_names=[n.split()[0] for n in names], source="toy_task.py")

    def metrics(self, result, cfg) -> dict:
        return {"springs": sorted(SPRINGS)}


TASK = CartTask()
