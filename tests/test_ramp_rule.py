"""The learned rule "push harder until the plant gives", on a toy task (not the bottle).

A plant holds still until the push exceeds its breakaway level, then slides against a lower
friction. The demonstrator ramps the push at a steady rate until the plant moves, then holds
the push near the friction. Each demonstration's plant breaks at another level (1.0-1.6), so
the ramps in the data stop at different heights. On a plant that never yields, a module
that learned the rule keeps ramping past every level it was shown; one that learned the
levels stops near where its demonstrations did. A gate on the states
(``model.inverse_inputs="state_gate"``, the default, or ``"state"``) must be the first.

The paper's GMR (``"all"``) is not checked here: whether it stops depends on its fit. With
the shared EM starts before issue 19 it stopped at a plateau 1.4 times the highest level
shown; since each candidate K starts as a lone fit would (issue 19), it picks other
Gaussians on this toy and ramps too. The bottle's ablation (docs/results.md) is where the
two are compared.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from torchmosaic.config import MixerConfig, ModelConfig
from torchmosaic.pipeline import fit_task_modules, make_task_mixer
from torchmosaic.task import Task

TASK = Task("push", ("position",), ("push",))
LEVELS = (1.0, 1.15, 1.3, 1.45, 1.6)
RATE = 0.02          # push per step while the plant holds


def demonstration(level: float, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Ramp until the push passes ``level``; then the push the sensor reads falls to the
    sliding friction within a few steps while the plant picks up speed (0.01 per step)."""
    push, position, states, actions = 0.05, 0.0, [], []
    moving, speed = False, 0.0
    while position < 0.5:
        if not moving:
            push += RATE * rng.uniform(0.9, 1.1)
            moving = push > level
        else:
            push += 0.5 * (0.4 * level - push) + rng.normal(0.0, 0.002)  # to the friction
            speed += 0.2 * (0.01 - speed)
            position += speed * rng.uniform(0.9, 1.1)
        states.append(position + rng.normal(0.0, 1e-4))
        actions.append([push + rng.normal(0.0, 1e-3)])
    return (torch.tensor(states, dtype=torch.float64),
            torch.tensor(actions, dtype=torch.float64))


def _mixer(inputs: str):
    rng = np.random.default_rng(0)
    episodes = [demonstration(level, rng) for level in LEVELS for _ in range(2)]
    model = dataclasses.replace(ModelConfig(), inverse_inputs=inputs, selection="bic",
                                forward_candidates=[2, 4], inverse_candidates=[2, 4, 6])
    modules, _ = fit_task_modules(episodes, [0] * len(episodes), TASK, model)
    return make_task_mixer(modules, TASK, MixerConfig(desired="progress"), episodes=episodes)


def _held_plant(mixer, steps: int = 200) -> np.ndarray:
    """The mixer on a plant that never moves; the push it gets back is the one it sent."""
    mixer.reset()
    push, out = np.array([0.05]), []
    for _ in range(steps):
        action, _ = mixer.step(0.0, 0.0, push)
        push = action.numpy()
        out.append(float(push[0]))
    return np.array(out)


@pytest.mark.parametrize("inputs", ["state", "state_gate"])
def test_a_module_trained_on_ramps_keeps_ramping_on_a_plant_that_holds(inputs):
    pushes = _held_plant(_mixer(inputs))
    shown = max(LEVELS) + RATE
    # the rule: past every level shown, still at the demonstrated rate
    assert pushes[-1] > 2.0 * shown, pushes[::20]
    late = np.diff(pushes[-50:]).mean()
    assert 0.5 * RATE < late < 1.5 * RATE, late
