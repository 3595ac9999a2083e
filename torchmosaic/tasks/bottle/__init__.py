"""The paper's bottle-cap task (the default): ``python -m torchmosaic.train +exp=b4``.

Episodes are the preprocessed turning cycles of the demonstrations (sec. 4.1-4.2,
:mod:`~torchmosaic.tasks.bottle.demonstrations`): state the cap angle, actions the torque
and the grip force (:data:`torchmosaic.data.BOTTLE`). Same-setup groups are setup x cycle
(the paper's threshold rule), the folds of held-out model selection are the repetitions,
and ``data.heldout_repetitions`` are held out. A compensation torque (Algorithm 2 line 16)
is the generic ``mixer.action_offset=[torque,0]``. Its evaluation hook is the MuJoCo robot
(:func:`torchmosaic.robot.evaluation.evaluate_checkpoint`, when ``robot.evaluate``).
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchmosaic._io import atomic_write_text
from torchmosaic.data.preprocess import BOTTLE
from torchmosaic.pipeline import EpisodeSet, LearningResult
from torchmosaic.tasks import TaskPlugin
from torchmosaic.tasks.bottle import config as bottle_config
from torchmosaic.tasks.bottle import demonstrations
from torchmosaic.tasks.bottle.demonstrations import cycle_angle
from torchmosaic.tasks.bottle.reference import robot_reference

__all__ = ["BottleTask", "figure7_recording"]


class BottleTask(TaskPlugin):
    """The bottle caps of the paper (see the module docstring)."""

    name = "bottle"
    task = BOTTLE
    evaluation = "torchmosaic.robot.evaluation:evaluate_checkpoint"
    evaluation_key = "robot"
    train_command = "python -m torchmosaic.train +exp=b4"
    evaluation_stage = "robot"
    preflight = "torchmosaic.robot.preflight:check_robot_config"
    viewer = "torchmosaic.robot.viewer:play_config"
    config_nodes = bottle_config.BOTTLE_NODES

    def check_config(self, check) -> None:
        bottle_config.check_bottle_keys(check, active=check.get("task.name") == self.name)

    def load(self, cfg, *, progress: bool = False) -> EpisodeSet:
        demos, source = demonstrations.load_demonstrations(cfg.data, progress=progress)
        train, heldout = demonstrations.split_repetitions(demos, cfg.data.heldout_repetitions)
        from torchmosaic.tasks.bottle.figures import group_name

        return EpisodeSet(
            episodes=demos.episodes(), train=train, heldout=heldout,
            names=[f"{s.label} r{s.repetition}" for s in demos.segments],
            labels=[s.label for s in demos.segments], groups=demos.groups(),
            group_names=[group_name(s) for s in demos.segments],
            folds=[int(s.repetition) for s in demos.segments], scale=demos.feature_scale,
            rate=float(cfg.data.rate),
            split_key="data.heldout_repetitions",
            split_fix="hold out another repetition (data.heldout_repetitions=[1]), or merge "
                      "clusters with a higher cluster.threshold",
            member_key="segments", kind="segments",
            member_names=[f"{s.label}_r{s.repetition}" for s in demos.segments],
            source=source, raw=demos)

    def extras(self, result: LearningResult, cfg, *, progress: bool = False) -> dict:
        demos = result.demos
        return {"cycle_angle": cycle_angle(demos, result.train_indices),
                "robot_reference": robot_reference(demos, result.clustering.labels,
                                                   result.train_indices, result.single,
                                                   cfg.cluster)}

    def metrics(self, result: LearningResult, cfg) -> dict:
        return {"cycle_angle": cycle_angle(result.demos, result.train_indices)}

    def hparams(self, cfg) -> dict:
        return {"bottle": cfg.bottle.name}

    def evaluates(self, config: dict) -> bool:
        return bool((config.get("robot") or {}).get("evaluate", True))

    def figures(self, result: LearningResult, run_dir: Path, writer=None) -> list[str]:
        from torchmosaic import figures
        from torchmosaic.tasks.bottle import figures as bottle_figures

        demos = result.demos
        labels = result.clustering.labels
        held = [demos[i] for i in result.heldout_indices]
        with torch.no_grad():
            seq = result.heldout_sequences
            out = result.mosaic(seq.s_t, seq.s_prev, seq.a_prev, seq.s_next)
        lengths = seq.mask.sum(1).tolist()
        traces = [out.responsibilities[b, :n].numpy() for b, n in enumerate(lengths)]
        trace_names = [f"{s.label} r{s.repetition} (cluster {int(labels[i]) + 1})"
                       for s, i in zip(held, result.heldout_indices)]
        order = sorted(range(len(traces)), key=lambda b: (b % 4, b))  # panels over clusters
        module_names = [m.name for m in result.mosaic.internal_models]
        recording = figure7_recording(demos)
        makers = {
            "bic": lambda: figures.bic_figure(
                [f["bic"] for f in result.module_fits],
                [name if f.get("selection", result.selection) == result.selection
                 else f"{name} ({f['selection']}: one segment)"
                 for name, f in zip(module_names, result.module_fits)],
                criterion=result.selection),
            "profiles": lambda: bottle_figures.profiles_figure(demos.segments, labels),
            "demonstration": lambda: bottle_figures.demonstration_figure(
                recording, n_cycles=max(s.cycle for s in demos.segments)),
            "responsibilities": lambda: figures.responsibility_figure(
                [traces[b] for b in order], [trace_names[b] for b in order], module_names),
        }
        if recording is None:
            del makers["demonstration"]
        written = figures.write_figures(makers, run_dir, writer)
        table = bottle_figures.table2_markdown(demos.segments, labels)
        atomic_write_text(Path(run_dir) / "table2.md", "# Clustering result (layout of the "
                          "paper's Table 2)\n\n" + table)
        if writer is not None:
            writer.add_text("table2", table)
        written.append("table2.md")
        return written


def figure7_recording(demos):
    """The aligned recording of Fig. 7: b4c3 repetition 1 (both phases distinct), else the
    first one; None when the demonstrations kept none."""
    aligned = list(getattr(demos, "aligned", []) or [])
    for rec in aligned:
        if rec.setup == "b4c3" and int(rec.repetition) == 1:
            return rec
    return aligned[0] if aligned else None


#: the plug-in :func:`torchmosaic.tasks.get_task` returns for ``task.name=bottle``
TASK = BottleTask()
