"""The bottle task's viewer hook (``python -m torchmosaic.play``), without a display: what it
hands MuJoCo's viewer."""

from __future__ import annotations

import dataclasses

import pytest
import torch

pytest.importorskip("mujoco")


@pytest.mark.slow
def test_the_viewer_plays_the_first_learned_controller_of_the_checkpoint(trained_run,
                                                                         monkeypatch):
    from torchmosaic.checkpoint import load_checkpoint, load_controllers
    from torchmosaic.data.bottle import load_bottle
    from torchmosaic.robot import viewer

    seen = {}
    monkeypatch.setattr(viewer, "view_episode", lambda source, robot, bottle, **kw: seen.update(
        source=source, robot=robot, bottle=bottle, **kw))
    config = {"robot": {"controllers": ["ramp", "single"]},
              "bottle": dataclasses.asdict(load_bottle("b1")),
              "checkpoint": str(trained_run.checkpoint), "seed": 3}
    viewer.play_config(config, log_dir=None)
    kind, entry = seen["source"]
    single = load_controllers(trained_run.checkpoint)["single"]
    assert kind == "mixer" and entry["spec"] == single.spec()
    assert all(torch.equal(entry["state_dict"][k], v) for k, v in single.state_dict().items())
    assert seen["bottle"].name == "b1" and seen["seed"] == 3
    assert seen["cycle_angle"] == pytest.approx(load_checkpoint(
        trained_run.checkpoint)["cycle_angle"])

    config.pop("checkpoint")                       # no checkpoint: the ramp
    viewer.play_config(config, log_dir=None)
    assert seen["source"][0] == "ramp"
