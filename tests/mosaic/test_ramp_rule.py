"""The learned rule "push harder until the plant gives", on a toy task (not the bottle).

A plant holds still until the push exceeds its breakaway level, then slides against a lower
friction. The demonstrator ramps the push at a steady rate until the plant moves, then holds
the push near the friction. Each demonstration's plant breaks at another level (1.0-1.6), so
the ramps in the data stop at different heights. On a plant that never yields, a module
that learned the rule keeps ramping past every level it was shown; one that learned the
levels stops near where its demonstrations did. A gate on the states
(``model.inverse_inputs="chain"``, the default, ``"state_gate"`` or ``"state"``) must be the
first.

With a second action, a hold force that the demonstrator sets from the push (a person's
grip from the load: ``hold = 0.3 + 2 push``, through a short lag), the later channel must
follow the first, past the data and after a disturbance. ``"chain"`` (the default)
conditions the hold on the push being commanded. On the plant that never yields it keeps
the ratio it was shown while the push goes on ramping (the other conditionings do too on
this toy). When the measured hold fed back is disturbed for one step (tripled, as a grip
sensor reads a squeeze the policy did not ask for), ``"chain"`` is back on its line at the
next step. ``"state_gate"``, ``"state"`` and ``"all"`` add the hold's increment to the
disturbed value and carry it on (still about 2.4 times the line 50 steps later): the grip
that jumped to the bottle hand's clamp and stayed there (docs/results.md).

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
from torchmosaic.pipeline import fit_modules, make_mixer
from torchmosaic.task import Task

TASK = Task("push", ("position",), ("push",))
HOLD_TASK = Task("push and hold", ("position",), ("push", "hold"))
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


def with_hold(states: torch.Tensor, actions: torch.Tensor, rng: np.random.Generator
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Add the hold force the demonstrator sets from the push: ``0.3 + 2 push`` (with a
    per-demonstration margin of +-5 %), reached through a first-order lag of 3 steps."""
    margin = rng.uniform(0.95, 1.05)
    hold, holds = 0.3, []
    for push in actions[:, 0].tolist():
        hold += (margin * (0.3 + 2.0 * push) - hold) / 3.0
        holds.append(hold + rng.normal(0.0, 1e-3))
    return states, torch.cat([actions, torch.tensor(holds, dtype=torch.float64)[:, None]], 1)


def _mixer(inputs: str, hold: bool = False):
    rng = np.random.default_rng(0)
    episodes = [demonstration(level, rng) for level in LEVELS for _ in range(2)]
    if hold:
        episodes = [with_hold(*episode, rng) for episode in episodes]
    task = HOLD_TASK if hold else TASK
    model = dataclasses.replace(ModelConfig(), inverse_inputs=inputs, selection="bic",
                                forward_candidates=[2, 4], inverse_candidates=[2, 4, 6])
    modules, _ = fit_modules(episodes, [0] * len(episodes), task, model)
    return make_mixer(modules, task, MixerConfig(desired="progress"), episodes=episodes)


def _held_plant(mixer, steps: int = 200, disturb: int | None = None) -> np.ndarray:
    """The mixer on a plant that never moves; the actions it gets back are the ones it sent
    (the last channel tripled at step ``disturb``). Returns the actions, shape (steps, d_a)."""
    mixer.reset()
    action, out = np.array([0.05, 0.4][:mixer.d_a]), []
    for t in range(steps):
        fed = action.copy()
        if t == disturb:
            fed[-1] *= 3.0
        action = mixer.step(0.0, 0.0, fed)[0].numpy()
        out.append(action)
    return np.array(out)


@pytest.mark.parametrize("inputs", ["chain", "state", "state_gate"])
def test_a_module_trained_on_ramps_keeps_ramping_on_a_plant_that_holds(inputs):
    pushes = _held_plant(_mixer(inputs))[:, 0]
    shown = max(LEVELS) + RATE
    # the rule: past every level shown, still at the demonstrated rate
    assert pushes[-1] > 2.0 * shown, pushes[::20]
    late = np.diff(pushes[-50:]).mean()
    assert 0.5 * RATE < late < 1.5 * RATE, late


def _hold_ratio(actions: np.ndarray) -> np.ndarray:
    """The hold over the demonstrator's rule for the push commanded (1: on the line)."""
    return actions[:, 1] / (0.3 + 2.0 * actions[:, 0])


def test_a_later_channel_follows_the_first_past_the_data():
    actions = _held_plant(_mixer("chain", hold=True))
    assert actions[-1, 0] > 2.0 * (max(LEVELS) + RATE), actions[::20, 0]
    # the hold for the push being commanded, as shown (+-5 % margins), at every step past
    # the data
    ratio = _hold_ratio(actions)[actions[:, 0] > max(LEVELS) + RATE]
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio[::10]


@pytest.mark.parametrize("inputs", ["chain", "state_gate", "all"])
def test_a_disturbed_later_channel_returns_to_its_line_only_under_chain(inputs):
    ratio = _hold_ratio(_held_plant(_mixer(inputs, hold=True), steps=150, disturb=100))
    assert abs(ratio[99] - 1.0) < 0.1, ratio[99]            # on the line before
    if inputs == "chain":
        assert np.all(np.abs(ratio[100:] - 1.0) < 0.1), ratio[100::10]
    else:    # the integrators carry the disturbance on
        assert ratio[100] > 2.0 and ratio[-1] > 1.5, ratio[100::10]
