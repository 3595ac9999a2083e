"""A third task, written as a user would write one (docs/tasks.md): pushing a cart on a spring.

The state is the cart's position and velocity ``(x, v)``, the action the pushing force
``f`` (d_s = 2, d_a = 1). The demonstrator holds the cart at a target against the spring:
``f = k x* + K_p (x* - x) - K_d v`` with the spring's own stiffness ``k``. Two springs (soft,
``k = 2``; stiff, ``k = 12``) are the two setups, so the modules to find are two: the same
rule with the force level of each spring. Each setup has 6 episodes of 90 steps at 50 Hz, the
last one of each held out.

The task has its own config node, ``cart`` (:class:`CartConfig`): the plug-in declares it in
``config_nodes`` and checks it in ``check_config``, so ``cart.episodes=8`` composes, shows in
``--help`` and fails with the key's name when it is bad, as the shared keys do.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchmosaic.pipeline import EpisodeSet
from torchmosaic.task import Task
from torchmosaic.tasks import TaskPlugin

DT = 0.02
STEPS = 90


@dataclass
class CartConfig:
    """The cart task's own keys (``task.name=cart``).

    Parameters
    ----------
    episodes : int
        Demonstrations per spring; the last one of each is held out.
    soft : float
        Stiffness (N/m) of the soft spring.
    stiff : float
        Stiffness (N/m) of the stiff spring.
    """

    episodes: int = 6
    soft: float = 2.0
    stiff: float = 12.0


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
    config_nodes = {"cart": CartConfig}

    def check_config(self, check) -> None:
        check.integer("cart.episodes", 2)          # one to hold out, one to train on
        check.positive("cart.soft")
        check.positive("cart.stiff")

    def load(self, cfg, *, progress: bool = False) -> EpisodeSet:
        own = CartConfig() if cfg is None else cfg.cart
        episodes, names, groups = [], [], []
        for g, (spring, k) in enumerate({"soft": own.soft, "stiff": own.stiff}.items()):
            for i in range(own.episodes):
                episodes.append(demonstrate(k, 0.3 + 0.04 * i, seed=100 * g + i))
                names.append(f"{spring} {i}")
                groups.append(g)
        n = own.episodes
        heldout = [i for i in range(len(episodes)) if i % n == n - 1]
        train = [i for i in range(len(episodes)) if i not in heldout]
        return EpisodeSet(episodes=episodes, train=train, heldout=heldout, names=names,
                          labels=[n.split()[0] for n in names],
                          groups=torch.as_tensor(groups),
                          group_names=[n.split()[0] for n in names], source="toy_task.py")

    def metrics(self, result, cfg) -> dict:
        return {"springs": ["soft", "stiff"], "episodes_per_spring": cfg.cart.episodes}


TASK = CartTask()
