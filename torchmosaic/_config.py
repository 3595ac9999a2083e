"""The shared part of the app's config: the schemas every task has, the config errors and
the checks, below the task plug-ins.

:mod:`torchmosaic.config` is the public face: it adds the nodes of the task plug-ins
(:mod:`torchmosaic.tasks`) to :class:`AppConfig` and checks a composed config. The learning
stages (:mod:`torchmosaic.pipeline`) and the plug-ins import this module, so that the
plug-ins can declare their own nodes without an import cycle. Nothing here imports Hydra.
"""


from __future__ import annotations

import dataclasses
import difflib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchmosaic.cluster import ALGORITHMS
from torchmosaic.dtw import METHODS, NORMALIZATIONS
from torchmosaic.gmm.selection import N_FOLDS, PATIENCE
from torchmosaic.mosaic.mixer import DESIRED, FILTER_DOMAINS, RESPONSIBILITIES
from torchmosaic.mosaic.models import INVERSE_INPUTS

__all__ = ["ConfigError", "MissingPathError", "ConfigChecks", "ClusterConfig", "ModelConfig",
           "MixerConfig", "LoggerConfig", "TaskConfig", "AppConfig", "known_tasks"]

_CANDIDATES = [1, 2, 3, 4, 6, 8, 10, 12, 16, 20, 25, 30, 40, 50, 60]

# The allowed values of each str option (scikit-learn's ``_parameter_constraints``): one
# tuple per option, in the module whose code branches on it (imported above) or, for the
# options only this app's stages read, here. Each field names its tuple in
# ``metadata["choices"]``; :func:`validate` and ``--help`` read them from there.
REFERENCES = ("barycenter", "medoid")
BACKENDS = ("local", "dask")
SELECTIONS = ("bic", "aic", "bic_effective", "heldout")   # gmm.selection.CRITERIA
TRAININGS = ("em", "gradient")


class ConfigError(ValueError):
    """An invalid config value; the message names the key, the value and the fix.

    :class:`MissingPathError` is the kind for a path key that names nothing (also a
    :class:`FileNotFoundError`).

    Attributes
    ----------
    key : str or None
        The dotted config key (``"mixer.smoothing"``), where one key is at fault.
    fix : str or None
        What to type instead, in command-line syntax (``"mixer.smoothing=0.95"``).
    """

    def __init__(self, message: str, *, key: str | None = None, fix: str | None = None):
        super().__init__(message)
        self.key = key
        self.fix = fix


class MissingPathError(ConfigError, FileNotFoundError):
    """A config key names a file or folder that does not exist."""

    def __init__(self, message: str, *, key: str | None = None, fix: str | None = None):
        ConfigError.__init__(self, message, key=key, fix=fix)

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class ClusterConfig:
    """Module discovery: pairwise DTW distances and Algorithm 1 (paper sec. 3.2.2, 4.3.1).

    Parameters
    ----------
    method : str
        Pairwise distance: ``"divergence"`` (soft-DTW divergence), ``"soft"`` or ``"dtw"``.
    gamma : float
        Soft-DTW smoothing (> 0).
    normalize : str
        ``"path"`` divides by the (soft) alignment path length, the paper's "average
        distance between corresponding points"; ``"none"`` keeps the raw cost.
    band : int or None
        Sakoe-Chiba radius (samples), ``None`` for no band.
    algorithm : str
        ``"algorithm1"`` (the paper's greedy passes) or ``"average"`` (scipy's average
        linkage cut at the same threshold, a reference).
    margin : float
        Threshold margin over the largest same-group distance (the paper's 10 %), >= 0.
    threshold : float, "auto" or None
        ``None``: the paper's rule above (needs same-setup groups); a number (> 0): a fixed
        clustering threshold; ``"auto"``: no labels needed, the cut of the average-linkage
        tree with the best mean silhouette (:func:`torchmosaic.cluster.threshold_auto`).
    reference : str
        Each module's reference trajectory: ``"barycenter"`` (the cluster's soft-DTW
        barycenter) or ``"medoid"`` (the member with the least summed distance to the
        others, from the distance matrix; no optimization).
    barycenter_gamma : float
        Soft-DTW smoothing of each cluster's barycenter (the module's reference trajectory).
    barycenter_max_iter : int
        Optimizer iterations of the barycenter.
    backend : str
        Where the pairwise matrix's tiles run: ``"local"`` (this process) or ``"dask"`` (a
        Dask cluster, ``pip install "torchmosaic[distributed]"``; docs/distributed.md).
    scheduler_address : str or None
        With ``backend="dask"``: the scheduler (``"tcp://host:8786"``); ``None`` starts a
        ``LocalCluster`` on this machine.
    tile_size : int
        Series per side of a tile of the pairwise matrix (>= 1); more tiles, more workers
        busy. The matrix does not depend on it.
    """

    method: str = field(default="divergence", metadata={"choices": METHODS})
    gamma: float = 0.1
    normalize: str = field(default="path", metadata={"choices": NORMALIZATIONS})
    band: int | None = None
    algorithm: str = field(default="algorithm1", metadata={"choices": ALGORITHMS})
    margin: float = 0.10
    threshold: Any = None  # float | "auto" | None (OmegaConf has no float-or-str union)
    reference: str = field(default="barycenter", metadata={"choices": REFERENCES})
    barycenter_gamma: float = 0.1
    barycenter_max_iter: int = 30
    backend: str = field(default="local", metadata={"choices": BACKENDS})
    scheduler_address: str | None = None
    tile_size: int = 256


@dataclass
class ModelConfig:
    """Forward/inverse GMMs per module (paper sec. 3.2.3, 4.3.2).

    Parameters
    ----------
    selection : str
        How the number of Gaussians is chosen (:func:`torchmosaic.gmm.select_n_components`):
        ``"bic"`` (the paper's Fig. 9, every 100 Hz sample counted as independent),
        ``"aic"`` (``-2 L + 2 p``, which penalizes components less than BIC does),
        ``"bic_effective"`` (BIC with the effective sample size: each segment's samples
        divided by the integrated autocorrelation time of its features) or ``"heldout"``
        (the likelihood of held-out segments, leaving one training repetition out in turn,
        then a refit on all of them). README.md, "Number of Gaussians", gives the
        measurements behind the default.
    forward_candidates : list of int
        Numbers of Gaussians tried for each forward model (paper Fig. 9).
    inverse_candidates : list of int
        The same for each inverse model.
    single_candidates : list of int
        The same for the single-module baseline trained on all data.
    heldout_folds : int
        Folds of ``selection="heldout"`` where there are no repetitions to leave out (a
        single training repetition, or the Task API without ``repetitions``): the segments
        are split into this many grouped folds, each segment whole in one fold
        (scikit-learn's ``GroupKFold``; fewer segments give one fold per segment), >= 2.
    selection_patience : int or None
        The candidate sweep (in ascending order) stops once this many candidates past the
        best one have not improved on it, >= 1; ``None`` fits every candidate.
        docs/results.md, "Number of Gaussians", gives its effect on the chosen numbers.
    max_iter : int
        EM iterations per fit.
    tol : float
        EM convergence tolerance on the mean log-likelihood.
    n_init : int
        EM restarts per candidate.
    reg_covar : float
        Added to every covariance diagonal (in the models' standardized features), > 0.
    inverse_reg_per_demo : float
        Size-aware variance floor of the inverse models, >= 0 (0 disables it): an inverse
        model fitted on n demonstration segments uses
        ``max(reg_covar, inverse_reg_per_demo / n)`` (in its standardized features).
        Samples within one segment are strongly autocorrelated (100 Hz, smooth), so the
        independent evidence grows with the number of segments, not of samples, and a
        module of 2 segments overfits the load and release transients with ``reg_covar``
        alone. The single baseline gets the same rule with all training segments.
    forward_reg_per_demo : float
        The same floor for the forward models, >= 0. It smooths their densities, so the
        responsibilities (eq. 13) are less overconfident on samples unlike the training
        ones. The default 0.02 for both (with ``mixer.filter_domain=log_likelihood``) is
        what makes MOSAIC's held-out error lower than the single GMM's; README.md, "Held-out
        action error", gives the measurements.
    differences : bool
        Model ``s_t - s_{t-1}`` (and ``a_t - a_{t-1}``) instead of ``s_t`` (``a_t``): an exact
        reparametrization with unit Jacobian that keeps the covariances well conditioned.
    inverse_inputs : str
        What each inverse model's command is conditioned on: ``"chain"`` (the action
        channels in the task's order: the first by ``"state_gate"``'s law on its own previous
        value, each later one a GMR on the states and the channels already commanded),
        ``"state_gate"`` (eq. 12's weights on the states ``s_t, s*_{t+1}``, each Gaussian's
        law on every input),
        ``"state"`` (the action increment on the states, added to ``a_{t-1}``) or ``"all"``
        (every input, the paper's GMR). :class:`torchmosaic.mosaic.InverseModel` says why;
        docs/results.md, "What the inverse model is conditioned on", gives the measurements
        behind the default.
    training : str
        ``"em"`` (EM per module, the default) or ``"gradient"`` (EM, then joint gradient
        fine-tuning of every GMM through the mixer on the action-prediction loss; every task,
        in the learning half they share).
    gradient_steps : int
        Optimizer steps of the fine-tuning.
    gradient_lr : float
        Adam learning rate of the fine-tuning (> 0).
    gradient_batch : int
        Segments per fine-tuning step.
    """

    selection: str = field(default="heldout", metadata={"choices": SELECTIONS})
    forward_candidates: list[int] = field(default_factory=lambda: list(_CANDIDATES))
    inverse_candidates: list[int] = field(default_factory=lambda: list(_CANDIDATES))
    single_candidates: list[int] = field(default_factory=lambda: list(_CANDIDATES))
    heldout_folds: int = N_FOLDS
    selection_patience: int | None = PATIENCE
    max_iter: int = 100
    tol: float = 1e-4
    n_init: int = 1
    reg_covar: float = 1e-6
    inverse_reg_per_demo: float = 0.02
    forward_reg_per_demo: float = 0.02
    differences: bool = True
    inverse_inputs: str = field(default="chain", metadata={"choices": INVERSE_INPUTS})
    training: str = field(default="em", metadata={"choices": TRAININGS})
    gradient_steps: int = 100
    gradient_lr: float = 3e-3
    gradient_batch: int = 16


@dataclass
class MixerConfig:
    """The MOSAIC mixer (paper sec. 3.3, 4.4).

    Parameters
    ----------
    smoothing : float
        Coefficient ``alpha`` of the first-order low-pass filter, in ``[0, 1)``; 0 disables
        the filter. On the responsibilities (``filter_domain=responsibility``, the paper's)
        ``lambda_bar_t = alpha * lambda_bar_{t-1} + (1 - alpha) * lambda_t``; on the
        log-likelihoods (``filter_domain=log_likelihood``, the default) the same recursion
        runs before the softmax. The default 0.8 averages the evidence over about 0.05 s at
        100 Hz (issue 18: chosen on the trained bottles b1 and b4, data seeds 0-2, with the
        wrist's ``robot.rendered_damping``; 0.95, the earlier default, about 0.2 s).
    filter_domain : str
        ``"log_likelihood"`` (default) or ``"responsibility"`` (the paper's sec. 4.4); see
        :class:`torchmosaic.mosaic.MosaicMixer`.
    responsibility : str
        ``"joint"``: eq. 13, the joint likelihood ``p(s_t, s_{t-1}, a_{t-1})``;
        ``"conditional"``: ``p(s_t | s_{t-1}, a_{t-1})`` as in the original MOSAIC.
    action_offset : list of float or None
        A constant added to the blended command, one value per action channel of the task
        (the bottle: ``[torque N·m, grip N]``; a torque offset is Algorithm 2 line 16's
        compensation). None (the default): no offset.
    desired : str
        Source of ``s*_{t+1}`` when the caller gives none (the paper names none, so this is
        a choice of ours): ``"progress"`` (the default: the responsibility-weighted velocity
        of the modules' barycenters at the barycenter angle the cap has reached, so a cap
        that is still stuck is asked to stay however long it takes to break it),
        ``"reference"`` (the same velocities indexed by time since ``reset()``: a cap that
        breaks later than the demonstrations' is asked to move while stuck) or
        ``"constant"`` (``s_t + desired_velocity * dt``). It matters only on the robot: the
        held-out metrics give the models the demonstrated ``s_{t+1}``.
    desired_velocity : float
        Cap velocity (rad/s) of ``desired="constant"``.

    The mixer's control period (``desired="constant"``'s step) is not a key of its own: it
    is ``1 / data.rate`` (``1 / lasa.rate`` for ``task=lasa``), the rate the models were
    trained at, and the robot's ``robot.control_rate_hz`` is ``data.rate`` too.
    """

    smoothing: float = 0.8
    filter_domain: str = field(default="log_likelihood",
                               metadata={"choices": FILTER_DOMAINS})
    responsibility: str = field(default="joint", metadata={"choices": RESPONSIBILITIES})
    action_offset: list[float] | None = None
    desired: str = field(default="progress", metadata={"choices": DESIRED})
    desired_velocity: float = 1.0


@dataclass
class LoggerConfig:
    """What the run writes besides checkpoint.pt and metrics.json.

    Parameters
    ----------
    tensorboard : bool
        Write TensorBoard logs under ``<run dir>/tensorboard``.
    figures : bool
        Write the PNG figures and the Table 2 markdown.
    progress : bool
        Show progress bars on stderr.
    """

    tensorboard: bool = True
    figures: bool = True
    progress: bool = True


#: task names added by :func:`torchmosaic.tasks.register_task` (beside the folders of
#: torchmosaic/tasks/, which :func:`known_tasks` lists without importing them)
_REGISTERED_TASKS: set[str] = set()


def known_tasks() -> tuple[str, ...]:
    """The values ``task.name`` may take: the task folders that ship and the registered
    tasks."""
    folder = Path(__file__).resolve().parent / "tasks"
    shipped = {p.name for p in folder.iterdir() if (p / "__init__.py").is_file()}
    return tuple(sorted(shipped | _REGISTERED_TASKS))


@dataclass
class TaskConfig:
    """Which task the app learns (``conf/task/*.yaml``).

    Parameters
    ----------
    name : str
        The task plug-in (:mod:`torchmosaic.tasks`): ``"bottle"`` (the paper's task; its
        nodes are ``data``, ``bottle`` and ``robot``), ``"lasa"`` (LASA handwriting; its node
        is ``lasa``), another folder of torchmosaic/tasks/ or a registered task. The nodes of
        the other tasks are kept at their defaults and not read.
    """

    name: str = field(default="bottle", metadata={"choices": known_tasks})


@dataclass
class AppConfig:
    """The training app's whole config (``conf/config.yaml``): the nodes every task shares.

    :func:`config_schema` adds the nodes of the tasks to these (``Config``).

    Parameters
    ----------
    seed : int
        Seed of the EM initializations and the fine-tuning.
    checkpoint : str or None
        The checkpoint that ``torchmosaic.evaluate`` evaluates and ``torchmosaic.play``
        plays. ``torchmosaic.train`` refuses it (a config error naming
        ``python -m torchmosaic.evaluate``): it always trains new models.
    episodes : int
        Episodes per controller of the task's evaluation (the bottle's robot).
    render : bool
        Render an episode to MP4 (the bottle's robot evaluation).
    objective : str
        Dotted key of metrics.json that the app returns (for sweepers), e.g.
        ``"heldout_rmse.mosaic"``.
    """

    seed: int = 0
    checkpoint: str | None = None
    episodes: int = 20
    render: bool = False
    objective: str = "heldout_rmse.mosaic"
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    mixer: MixerConfig = field(default_factory=MixerConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    task: TaskConfig = field(default_factory=TaskConfig)


class ConfigChecks:
    """The checks of :func:`validate`, for a task's ``check_config`` too: each names the
    dotted key, the value and the fix in a :class:`ConfigError`.

    Parameters
    ----------
    cfg : Config, DictConfig or mapping
        The composed config.
    """

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg

    def get(self, key: str) -> Any:
        """The value of the dotted ``key``."""
        return _get(self.cfg, key)

    def fail(self, key: str, problem: str, fix: str) -> None:
        """Raise :class:`ConfigError`: ``key`` has ``problem``; ``fix`` says what to set."""
        raise ConfigError(f"config key {key!r}: {problem} (got {self.get(key)!r}); {fix}",
                          key=key, fix=fix)

    def number(self, key: str) -> float:
        """The value of ``key``, which must be a finite number."""
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value):
            self.fail(key, "must be a finite number", "set it to a number")
        return float(value)

    def positive(self, key: str) -> None:
        """``key`` must be a number > 0."""
        if self.number(key) <= 0:
            self.fail(key, "must be > 0", f"set {key}=<a positive value>")

    def integer(self, key: str, low: int) -> None:
        """``key`` must be an integer >= ``low``."""
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            self.fail(key, f"must be an integer >= {low}", f"set {key}=<an integer >= {low}>")


def _documented_fields(schema: type) -> dict[str, str]:
    """``{field: description}`` from the ``Parameters`` section of ``schema``'s numpy-style
    docstring (the one place a field is described)."""
    import inspect

    lines = inspect.cleandoc(schema.__doc__ or "").splitlines()
    if "Parameters" not in lines:
        return {}
    described, name = {}, None
    for line in lines[lines.index("Parameters") + 2:]:
        entry = re.match(r"^(\w+) : ", line)
        if entry:
            name = entry.group(1)
            described[name] = ""
        elif line.startswith("    ") and name is not None:
            described[name] = f"{described[name]} {line.strip()}".strip()
        elif line.strip():                 # unindented prose: the section has ended
            break
    return described


def _one_line(text: str) -> str:
    """The first sentence of a docstring entry, its reST markup turned to plain text."""
    text = re.sub(r":\w+:`~?([^`<]*?)(?: <[^>]*>)?`", r"\1", text)   # :class:`~a.B` -> a.B
    text = text.replace("``", "")
    for end in re.finditer(r"\.\s+(?=[A-Z(])", text):    # not after "e.g", "sec", "eq"...
        if not re.search(r"(\be\.g|\bi\.e|\bsec|\beq|\bFig|\bcf)$", text[:end.start()]):
            text = text[:end.start()]
            break
    return text.rstrip(".") + "."


def _schemas(schema: type, prefix: str = "") -> list[tuple[type, str]]:
    """``schema`` and every nested schema below it, each with its key prefix."""
    found = [(schema, prefix)]
    for f in dataclasses.fields(schema):
        sub = _sub_schema(f)
        if sub is not None:
            found.extend(_schemas(sub, f"{prefix}{f.name}."))
    return found


def _field_default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _cli(value: Any) -> str:
    """``value`` as it is typed on the command line (``[a,b]``, ``null``, ``true``)."""
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_cli(v) for v in value) + "]"
    if value is None:
        return "null"
    return str(value).lower() if isinstance(value, bool) else str(value)


def _get(cfg: Any, dotted: str) -> Any:
    node = cfg
    for part in dotted.split("."):
        node = node[part] if isinstance(node, Mapping) else getattr(node, part)
    return node


def _sub_schema(f: dataclasses.Field) -> type | None:
    """The dataclass of a nested config node, or None for a leaf field."""
    if f.default_factory is dataclasses.MISSING:
        return None
    default = f.default_factory()
    return type(default) if dataclasses.is_dataclass(default) else None


def nearest_key(key: str, known: list[str]) -> str | None:
    """The known dotted key closest to ``key`` (same group first), or None if none is close."""
    parent = key.rpartition(".")[0]
    siblings = [k for k in known if k.rpartition(".")[0] == parent]
    leaf = key.rpartition(".")[2]
    close = difflib.get_close_matches(leaf, [k.rpartition(".")[2] for k in siblings], n=1,
                                      cutoff=0.6)
    if close:
        return f"{parent}.{close[0]}" if parent else close[0]
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    return close[0] if close else None
