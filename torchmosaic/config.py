"""Config schemas of the training app: plain dataclasses, one per config group.

Nothing here imports Hydra. :mod:`torchmosaic._hydra` registers these schemas in Hydra's
ConfigStore, so a typo in a key fails at composition; each entry point calls
:func:`validate` first thing, so a bad value (``cluster.gamma <= 0``, ``cluster.margin < 0``,
``mixer.smoothing`` outside ``[0, 1)``, ...) fails at start-up with a message naming the key.

Groups (``conf/<group>/*.yaml``): ``data``, ``cluster``, ``model``, ``mixer``, ``robot``
(schema :class:`torchmosaic.robot.config.RobotConfig`), ``bottle`` (schema
:class:`torchmosaic.data.bottle.Bottle`), ``logger``, ``task``
(``bottle`` or ``lasa``), ``exp`` (experiments, ``# @package _global_``) and ``hydra``.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchmosaic.cluster import ALGORITHMS
from torchmosaic.data.bottle import Bottle, bottle_from_dict, load_bottle
from torchmosaic.data.recording import DEFAULT_SETUPS, FORMATS, ON_ERROR
from torchmosaic.data.rosbag import DEFAULT_TOPICS
from torchmosaic.dtw import METHODS, NORMALIZATIONS
from torchmosaic.gmm.selection import N_FOLDS, PATIENCE
from torchmosaic.mosaic.mixer import DESIRED, FILTER_DOMAINS, RESPONSIBILITIES
from torchmosaic.mosaic.models import INVERSE_INPUTS
from torchmosaic.robot.config import RobotConfig, robot_config_from_dict

__all__ = [
    "ConfigError",
    "MissingPathError",
    "DataConfig",
    "ClusterConfig",
    "ModelConfig",
    "MixerConfig",
    "Bottle",
    "LoggerConfig",
    "TaskConfig",
    "LasaConfig",
    "Config",
    "RobotConfig",
    "validate",
    "check_known_keys",
    "check_override_keys",
    "schema_keys",
    "schema_fields",
    "option_choices",
    "key_descriptions",
    "GROUP_SCHEMAS",
]

#: the bottle of ``conf/config.yaml``'s defaults list, which the schema's default loads
DEFAULT_BOTTLE = "b4"
_CANDIDATES = [1, 2, 3, 4, 6, 8, 10, 12, 16, 20, 25, 30, 40, 50, 60]

# The allowed values of each str option (scikit-learn's ``_parameter_constraints``): one
# tuple per option, in the module whose code branches on it (imported above) or, for the
# options only this app's stages read, here. Each field names its tuple in
# ``metadata["choices"]``; :func:`validate` and ``--help`` read them from there.
SOURCES = ("synthetic", "folder")
FEATURE_SCALES = ("physical", "zscore")
REFERENCES = ("barycenter", "medoid")
BACKENDS = ("local", "dask")
SELECTIONS = ("bic", "bic_effective", "heldout")   # of gmm.selection.CRITERIA: no AIC here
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
class DataConfig:
    """Where the demonstrations come from and how they are preprocessed (paper sec. 4.1-4.2).

    Parameters
    ----------
    source : str
        ``"synthetic"``: run the synthetic demonstrator (cached under ``cache_dir``, keyed by
        the hash of this config); ``"folder"``: read recordings from ``folder``.
    folder : str or None
        Folder of recordings (one sub-folder per demonstration) when ``source="folder"``.
    setups : list of str
        Setups to synthesize (bottle + cap, e.g. ``"b4c3"``).
    repetitions : int
        Repetitions per setup.
    seed : int
        Seed of the synthetic demonstrator.
    rate : float
        Resampling rate (Hz) of the preprocessing: the one rate of the bottle task. The
        mixer's control period is ``1 / rate``, and ``robot.control_rate_hz`` follows it
        (``${data.rate}`` in ``conf/robot/default.yaml``).
    cutoff_hz : float or None
        Low-pass cutoff (Hz); ``None`` keeps the preprocessing's default.
    n_cycles : int
        Turning cycles kept per demonstration.
    heldout_repetitions : list of int
        Repetitions held out for evaluation; the models train on the others. The clustering
        (module discovery) uses every repetition, as the paper does.
    feature_scale : str
        What the clustering divides ``[angle, torque, grip]`` by before soft-DTW:
        ``"physical"`` (fixed physical scales, 2 pi rad, 1 N·m and 500 N:
        :data:`torchmosaic.data.preprocess.DEFAULT_FEATURE_SCALE`) or ``"zscore"`` (each
        channel's standard deviation over all segments). README.md, "Calibration", gives
        the effect on the clustering.
    cache_dir : str
        Cache of synthesized data sets (relative paths are relative to the working directory).
    on_error : str
        ``"raise"`` (fail listing every bad recording) or ``"skip"`` (skip them with a warning).
    accept_out_of_range : bool
        Use recordings whose readings lie outside their channel's physical range (torque in
        N·mm instead of N·m, say) with a warning instead of failing on them.
    format : str
        How the recordings in ``folder`` are stored: ``"csv"`` (``docs/recording-format.md``)
        or ``"rosbag"`` (one ROS 1 / ROS 2 / MCAP bag and a meta.json per demonstration,
        ``docs/rosbag.md``; ``pip install "torchmosaic[ros]"``).
    topics : dict
        The topic map of ``format="rosbag"``: per sensor (``ft``, ``mocap``, ``hand``,
        ``tactile``) its ``topic``, message ``type`` and ``fields`` (recording column ->
        dotted field path); :data:`torchmosaic.data.rosbag.DEFAULT_TOPICS` by default.
    """

    source: str = field(default="synthetic", metadata={"choices": SOURCES})
    folder: str | None = None
    setups: list[str] = field(default_factory=lambda: list(DEFAULT_SETUPS))
    repetitions: int = 3
    seed: int = 0
    rate: float = 100.0
    cutoff_hz: float | None = None
    n_cycles: int = 4
    heldout_repetitions: list[int] = field(default_factory=lambda: [3])
    feature_scale: str = field(default="physical", metadata={"choices": FEATURE_SCALES})
    cache_dir: str = "outputs/.cache"
    on_error: str = field(default="raise", metadata={"choices": ON_ERROR})
    accept_out_of_range: bool = False
    format: str = field(default="csv", metadata={"choices": FORMATS})
    topics: dict[str, Any] = field(default_factory=lambda: copy.deepcopy(DEFAULT_TOPICS))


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
        runs before the softmax, and 0.95 averages the evidence over about 0.2 s at 100 Hz.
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

    smoothing: float = 0.95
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


TASKS = ("bottle", "lasa")
#: task names added by :func:`torchmosaic.tasks.register_task` (beside the folders of
#: torchmosaic/tasks/, which :func:`known_tasks` lists without importing them)
_REGISTERED_TASKS: set[str] = set()


def known_tasks() -> tuple[str, ...]:
    """The values ``task.name`` may take: the task folders that ship (:data:`TASKS` among
    them) and the registered tasks."""
    folder = Path(__file__).resolve().parent / "tasks"
    shipped = {p.name for p in folder.iterdir() if (p / "__init__.py").is_file()}
    return tuple(sorted(shipped | set(TASKS) | _REGISTERED_TASKS))


_LASA_SHAPES = ["Angle", "CShape", "Sine", "Worm", "Multi_Models_1"]


@dataclass
class TaskConfig:
    """Which task the app learns (``conf/task/*.yaml``): the paper's bottle or LASA.

    Parameters
    ----------
    name : str
        ``"bottle"`` (the paper's task; the ``data``, ``bottle`` and ``robot`` groups apply)
        or ``"lasa"`` (LASA handwriting, :mod:`torchmosaic.tasks.lasa`; the ``lasa`` keys apply,
        the ``data`` group and the robot stage do not).
    """

    name: str = field(default="bottle", metadata={"choices": known_tasks})


@dataclass
class LasaConfig:
    """The LASA handwriting task's own keys (``task=lasa``; docs/lasa.md).

    Parameters
    ----------
    shapes : list of str
        LASA files whose demonstrations form the pool (module discovery runs on all of
        them, without labels).
    heldout_index : int
        Which demonstration of each pattern (a shape, or a pattern of a Multi_Models file)
        is held out for the reproduction: its index among that pattern's demonstrations
        (``-1``: the last). The models train on the others.
    rate : float
        Resampling rate (Hz) of the demonstrations (:mod:`torchmosaic.data.lasa`), and so
        the rate of the reproduction's control loop: the mixer's period is ``1 / rate``.
    scale : list of float
        What the clustering divides ``[x, y, vx, vy]`` (mm, mm/s) by before soft-DTW.
    """

    shapes: list[str] = field(default_factory=lambda: list(_LASA_SHAPES))
    heldout_index: int = -1
    rate: float = 25.0
    scale: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 10.0])


@dataclass
class Config:
    """The training app's whole config (``conf/config.yaml``).

    Parameters
    ----------
    seed : int
        Seed of the EM initializations and the fine-tuning.
    checkpoint : str or None
        The checkpoint that ``torchmosaic.evaluate`` evaluates and ``torchmosaic.play``
        plays. ``torchmosaic.train`` refuses it (a config error naming
        ``python -m torchmosaic.evaluate``): it always trains new models.
    episodes : int
        Robot episodes per controller.
    render : bool
        Render an episode to MP4 (robot evaluation).
    objective : str
        Dotted key of metrics.json that the app returns (for sweepers), e.g.
        ``"heldout_rmse.mosaic"``.
    """

    seed: int = 0
    checkpoint: str | None = None
    episodes: int = 20
    render: bool = False
    objective: str = "heldout_rmse.mosaic"
    data: DataConfig = field(default_factory=DataConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    mixer: MixerConfig = field(default_factory=MixerConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    bottle: Bottle = field(default_factory=lambda: load_bottle(DEFAULT_BOTTLE))
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    lasa: LasaConfig = field(default_factory=LasaConfig)


#: group name -> schema, for the ConfigStore
GROUP_SCHEMAS = {
    "data": DataConfig,
    "cluster": ClusterConfig,
    "model": ModelConfig,
    "mixer": MixerConfig,
    "robot": RobotConfig,
    "bottle": Bottle,
    "logger": LoggerConfig,
    "task": TaskConfig,
}


def schema_fields(schema: type = Config, prefix: str = "") -> dict[str, dataclasses.Field]:
    """Every leaf field of ``schema`` by its dotted key (``"mixer.smoothing"``), in order."""
    leaves = {}
    for f in dataclasses.fields(schema):
        sub = _sub_schema(f)
        if sub is None:
            leaves[prefix + f.name] = f
        else:
            leaves.update(schema_fields(sub, f"{prefix}{f.name}."))
    return leaves


def option_choices(schema: type = Config) -> dict[str, tuple[tuple, Any]]:
    """``{key: (allowed values, default)}`` of every option that declares its choices.

    The choices are the field's ``metadata["choices"]``: the very tuple that the code using
    the option checks (:data:`torchmosaic.mosaic.mixer.FILTER_DOMAINS`, ...), or a function
    that returns it when the choices can grow (``task.name``: :func:`known_tasks`). For a list
    option (``robot.controllers``) they are the allowed entries.
    """
    def resolved(choices):
        return tuple(choices()) if callable(choices) else choices

    return {key: (resolved(f.metadata["choices"]), _field_default(f))
            for key, f in schema_fields(schema).items() if "choices" in f.metadata}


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


def key_descriptions(schema: type = Config) -> dict[str, str]:
    """``{dotted key: one-line description}`` of every leaf key of ``schema``, read from the
    dataclasses' docstrings (what ``python -m torchmosaic.train --help`` lists); a key whose
    field has no docstring entry gets ``""``."""
    described = {}
    for f_schema, prefix in _schemas(schema):
        entries = _documented_fields(f_schema)
        for f in dataclasses.fields(f_schema):
            if _sub_schema(f) is None:
                text = entries.get(f.name, "")
                described[prefix + f.name] = _one_line(text) if text else ""
    return described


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


def validate(cfg: Any) -> Any:
    """Check the values of a composed config; raise :class:`ConfigError` naming the key.

    Parameters
    ----------
    cfg : Config, DictConfig or mapping
        The composed config.

    Returns
    -------
    cfg, unchanged.
    """
    check_known_keys(cfg)

    def fail(key: str, problem: str, fix: str) -> None:
        raise ConfigError(f"config key {key!r}: {problem} (got {_get(cfg, key)!r}); {fix}",
                          key=key, fix=fix)

    def number(key: str) -> float:
        value = _get(cfg, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail(key, "must be a finite number", "set it to a number")
        return float(value)

    def positive(key: str) -> None:
        if number(key) <= 0:
            fail(key, "must be > 0", f"set {key}=<a positive value>")

    def integer(key: str, low: int) -> None:
        value = _get(cfg, key)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            fail(key, f"must be an integer >= {low}", f"set {key}=<an integer >= {low}>")

    for key, (options, default) in option_choices().items():
        value = _get(cfg, key)
        for item in (value if isinstance(value, (list, tuple)) or type(value).__name__ ==
                     "ListConfig" else [value]):
            if item not in options:
                fail(key, f"must be one of {list(options)}" if item is value else
                     f"has {item!r}, not one of {list(options)}", f"set {key}={_cli(default)}")

    def candidates(key: str) -> None:
        value = list(_get(cfg, key))
        if not value or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in value):
            fail(key, "must be a non-empty list of integers >= 1", f"set {key}=[2,4,8]")

    # data
    topics = _get(cfg, "data.topics") or {}
    unknown = sorted(set(topics) - set(DEFAULT_TOPICS))
    if unknown:
        fail("data.topics", f"names unknown sensor(s) {unknown}; the sensors are "
             f"{sorted(DEFAULT_TOPICS)}", "set data.topics.<sensor>.topic=<topic>")
    for sensor, entry in topics.items():
        for name in set(entry or {}) - set(DEFAULT_TOPICS[sensor]):
            close = difflib.get_close_matches(name, list(DEFAULT_TOPICS[sensor]), n=1)
            key = f"data.topics.{sensor}.{close[0] if close else 'topic'}"
            raise ConfigError(
                f"config key 'data.topics.{sensor}.{name}' is unknown: a sensor of the topic "
                f"map has the keys {sorted(DEFAULT_TOPICS[sensor])}", key=key,
                fix=f"{key}=<value>")
    if _get(cfg, "data.source") == "folder" and not _get(cfg, "data.folder"):
        fail("data.folder", "is required when data.source=folder",
             "set data.folder=<folder of recordings>")
    if not list(_get(cfg, "data.setups")):
        fail("data.setups", "must name at least one setup", "set data.setups=[b1c3,b4c3]")
    integer("data.repetitions", 2)
    integer("data.n_cycles", 1)
    positive("data.rate")
    if _get(cfg, "data.cutoff_hz") is not None:
        positive("data.cutoff_hz")
        if number("data.cutoff_hz") >= number("data.rate") / 2:
            fail("data.cutoff_hz", "must be below the Nyquist frequency data.rate / 2",
                 "lower data.cutoff_hz")
    held = list(_get(cfg, "data.heldout_repetitions"))
    reps = _get(cfg, "data.repetitions")
    if not held or any(not isinstance(r, int) or r < 1 or r > reps for r in held) \
            or len(set(held)) >= reps:
        fail("data.heldout_repetitions",
             f"must be a non-empty list of repetitions in 1..{reps} that leaves at least one "
             "for training", "set data.heldout_repetitions=[3]")
    # cluster
    positive("cluster.gamma")
    if _get(cfg, "cluster.band") is not None:
        integer("cluster.band", 1)
    if number("cluster.margin") < 0:
        fail("cluster.margin", "must be >= 0", "set cluster.margin=0.10")
    if _get(cfg, "cluster.threshold") is not None and _get(cfg, "cluster.threshold") != "auto":
        if isinstance(_get(cfg, "cluster.threshold"), str):
            fail("cluster.threshold", "must be a positive number, auto, or null (the paper's "
                 "rule)", "set cluster.threshold=auto")
        positive("cluster.threshold")
    positive("cluster.barycenter_gamma")
    integer("cluster.barycenter_max_iter", 1)
    address = _get(cfg, "cluster.scheduler_address")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        fail("cluster.scheduler_address", "must be a Dask scheduler address or null",
             "set cluster.scheduler_address=tcp://host:8786 (null: a local cluster)")
    integer("cluster.tile_size", 1)
    # model
    for key in ("model.forward_candidates", "model.inverse_candidates", "model.single_candidates"):
        candidates(key)
    integer("model.heldout_folds", 2)
    if _get(cfg, "model.selection_patience") is not None:
        integer("model.selection_patience", 1)
    integer("model.max_iter", 1)
    if number("model.tol") < 0:
        fail("model.tol", "must be >= 0", "set model.tol=1e-4")
    integer("model.n_init", 1)
    positive("model.reg_covar")
    for key in ("model.inverse_reg_per_demo", "model.forward_reg_per_demo"):
        if number(key) < 0:
            fail(key, "must be >= 0", f"set {key}=0 (off) or e.g. 0.02")
    integer("model.gradient_steps", 1)
    positive("model.gradient_lr")
    integer("model.gradient_batch", 1)
    # mixer
    smoothing = number("mixer.smoothing")
    if not 0.0 <= smoothing < 1.0:
        fail("mixer.smoothing", "the low-pass filter coefficient must lie in [0, 1)",
             "set mixer.smoothing=0.95 (0 disables the filter)")
    offset = _get(cfg, "mixer.action_offset")
    if offset is not None:
        values = [offset] if isinstance(offset, (int, float, str)) else list(offset)
        if not values or any(isinstance(v, bool) or not isinstance(v, (int, float))
                             or not math.isfinite(v) for v in values):
            fail("mixer.action_offset", "must be a list of finite numbers, one per action "
                 "channel (the bottle: [torque, grip])", "set mixer.action_offset=[0.1,0]")
    number("mixer.desired_velocity")
    # lasa (torchmosaic.tasks.lasa.check_shapes checks the file names, before the run)
    shapes = _get(cfg, "lasa.shapes")
    if isinstance(shapes, str) or not list(shapes) or \
            not all(isinstance(x, str) and x for x in shapes):
        fail("lasa.shapes", "must be a non-empty list of LASA file names",
             "set lasa.shapes=[Angle,Sine]")
    twice = [name for i, name in enumerate(shapes) if name in list(shapes)[:i]]
    if twice:
        unique = list(dict.fromkeys(shapes))
        fail("lasa.shapes", f"lists {twice[0]!r} more than once: its demonstrations would "
             "be loaded twice, and a copy of each held-out one would be trained on",
             f"set lasa.shapes=[{','.join(unique)}]")
    index = _get(cfg, "lasa.heldout_index")
    if isinstance(index, bool) or not isinstance(index, int):
        fail("lasa.heldout_index", "must be an integer (-1: the last demonstration)",
             "set lasa.heldout_index=-1")
    positive("lasa.rate")
    scale = list(_get(cfg, "lasa.scale"))
    if len(scale) != 4 or any(isinstance(v, bool) or not isinstance(v, (int, float))
                              or not math.isfinite(v) or v <= 0 for v in scale):
        fail("lasa.scale", "must be 4 positive numbers (x, y in mm; vx, vy in mm/s)",
             "set lasa.scale=[10,10,10,10]")
    # top level
    integer("episodes", 1)
    if not isinstance(_get(cfg, "objective"), str) or not _get(cfg, "objective"):
        fail("objective", "must be a dotted metrics.json key", "set objective=heldout_rmse.mosaic")
    # bottle: Bottle's own checks
    bottle = _get(cfg, "bottle")
    try:
        bottle_from_dict(dataclasses.asdict(bottle) if isinstance(bottle, Bottle)
                         else dict(bottle), source="config group 'bottle'")
    except ValueError as error:
        # Bottle's messages name the field they are about
        found = re.search(r"field '(\w+)'", str(error))
        key = f"bottle.{found.group(1)}" if found else "bottle"
        where = f"config key {key!r}" if found else "config group 'bottle'"
        raise ConfigError(f"{where}: {error}", key=key,
                          fix=f"{key}=<a valid value> (the bottles: conf/bottle/*.yaml)"
                          ) from None
    # robot: RobotConfig validates itself
    robot = _get(cfg, "robot")
    try:
        robot = robot_config_from_dict(robot if isinstance(robot, RobotConfig) else dict(robot))
    except ValueError as error:
        # the robot schema's messages start with the key they are about
        found = re.search(r"\brobot\.\w+", str(error))
        key = found.group(0) if found else "robot"
        raise ConfigError(f"config group 'robot': {error}", key=key,
                          fix=f"{key}=<a valid value> (defaults: conf/robot/default.yaml)"
                          ) from None
    if _get(cfg, "task.name") == "bottle" and robot.control_rate_hz != number("data.rate"):
        # one rate: the robot runs the models at the rate they were trained at
        raise ConfigError(
            f"config key 'robot.control_rate_hz': the controller runs the models at the rate "
            f"of their demonstrations, data.rate (got {robot.control_rate_hz:g} Hz and "
            f"data.rate={number('data.rate'):g} Hz)", key="robot.control_rate_hz",
            fix="on the command line set data.rate=<Hz> alone: robot.control_rate_hz follows "
                "it (${data.rate} in conf/robot/default.yaml); in a Config built in Python, "
                "give robot.control_rate_hz the value of data.rate")
    if robot.model_path is not None and not Path(robot.model_path).is_file():
        raise MissingPathError(
            f"config key 'robot.model_path': no MJCF file at {robot.model_path} (relative "
            f"paths start at the working folder, {Path.cwd()})", key="robot.model_path",
            fix="robot.model_path=<an existing MJCF .xml file>, or robot.model_path=null for "
                "the shipped arm (assets/iiwa14.xml)")
    return cfg


# ---- unknown keys -----------------------------------------------------------------------

def _sub_schema(f: dataclasses.Field) -> type | None:
    """The dataclass of a nested config node, or None for a leaf field."""
    if f.default_factory is dataclasses.MISSING:
        return None
    default = f.default_factory()
    return type(default) if dataclasses.is_dataclass(default) else None


def schema_keys(schema: type = Config, prefix: str = "") -> list[str]:
    """Every dotted key of ``schema``, nodes and leaves (``"mixer"``, ``"mixer.smoothing"``)."""
    keys = []
    for f in dataclasses.fields(schema):
        key = prefix + f.name
        keys.append(key)
        sub = _sub_schema(f)
        if sub is not None:
            keys.extend(schema_keys(sub, key + "."))
    return keys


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


#: keys that moved or went: old key -> (the key to set instead, why)
MOVED_KEYS = {
    **{f"task.{name}": (f"lasa.{name}", "LASA's keys have their own node, lasa")
       for name in ("shapes", "heldout_index", "rate", "scale")},
    "mixer.dt": ("data.rate", "the control period is derived from the one rate, 1 / data.rate "
                 "(1 / lasa.rate for task=lasa)"),
    "mixer.compensation_torque": ("mixer.action_offset", "the offset is one value per action "
                                  "channel of the task (the bottle: [torque, grip])"),
}


def _unknown_key_error(key: str, where: str, value: str | None = None) -> ConfigError:
    if key in MOVED_KEYS:
        new, why = MOVED_KEYS[key]
        if key == "mixer.dt":          # a period in s; the rate in Hz
            try:
                value = f"{1.0 / float(value):g}"
            except (TypeError, ValueError, ZeroDivisionError):
                value = None
        elif key == "mixer.compensation_torque" and value is not None:   # the torque channel
            value = f"[{value},0]"
        return ConfigError(f"config key {key!r} ({where}) is now {new}: {why}", key=key,
                           fix=f"{new}={'<value>' if value is None else value}")
    known = schema_keys()
    suggestion = nearest_key(key, known)
    parent = key.rpartition(".")[0]
    if suggestion is not None:
        hint = f"did you mean {suggestion}?"
        fix = f"{suggestion}={'<value>' if value is None else value}"
    else:
        siblings = sorted(k.rpartition(".")[2] for k in known if k.rpartition(".")[0] == parent)
        hint = (f"the keys of {parent or 'the top level'} are {siblings}" if siblings
                else f"remove {key}")
        fix = f"remove {key}"
    return ConfigError(f"unknown config key {key!r} ({where}): nothing reads it, so it would "
                       f"be saved and ignored; {hint}", key=key, fix=fix)


def check_known_keys(cfg: Any, schema: type = Config, prefix: str = "") -> None:
    """Raise :class:`ConfigError` for a key of ``cfg`` that ``schema`` does not define.

    Keys added with ``+`` on the command line (``+mixer.smothing=0.5``) or by an ``exp``
    file end up in the composed config without failing composition; this catches them and
    names the nearest known key.

    Parameters
    ----------
    cfg : DictConfig or mapping
        The composed config (a dataclass instance cannot hold unknown keys and is skipped).
    """
    if not isinstance(cfg, Mapping):
        return
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for name in cfg.keys():
        key = prefix + str(name)
        if name not in fields:
            value = cfg[name]
            value = (str(value).lower() if isinstance(value, bool) else str(value)
                     if isinstance(value, (int, float, str)) else None)
            raise _unknown_key_error(key, "in the composed config", value)
        sub = _sub_schema(fields[name])
        if sub is not None:
            check_known_keys(cfg[name], sub, key + ".")


def check_override_keys(overrides: list[str], groups: set[str]) -> None:
    """Check the keys of command-line overrides against the schema, before Hydra runs.

    Hydra rejects ``mixer.smothing=0.5`` by suggesting ``+mixer.smothing=0.5``, which then
    adds a key nothing reads; this check names the nearest known key instead.

    Parameters
    ----------
    overrides : list of str
        Command-line arguments; flags (``-m``, ``--cfg``) and their values are skipped.
    groups : set of str
        Config group names (``data``, ``exp``, ``hydra/launcher``...): choosing one is fine.
    """
    known = set(schema_keys())
    # a leaf whose value is a free-form mapping (data.topics): its sub-keys are validate()'s
    mappings = tuple(k + "." for k in known if isinstance(_default(k), dict))
    for arg in overrides:
        if arg.startswith("-") or "=" not in arg and not arg.startswith("~"):
            continue
        key = arg.split("=", 1)[0].lstrip("~+").split("@", 1)[0].strip()
        if not key or key == "hydra" or key.startswith("hydra.") or key.startswith("hydra/") \
                or key in groups or "/" in key:
            continue
        if key not in known and not key.startswith(mappings):
            value = arg.split("=", 1)[1] if "=" in arg else None
            raise _unknown_key_error(key, f"from the command-line argument {arg!r}", value)


def _default(key: str) -> Any:
    """The schema's default of a dotted key (None for a required one)."""
    schema, value = Config, None
    for part in key.split("."):
        if schema is None:
            return None
        f = {f.name: f for f in dataclasses.fields(schema)}[part]
        value = f.default_factory() if f.default_factory is not dataclasses.MISSING else \
            f.default
        schema = type(value) if dataclasses.is_dataclass(value) else None
    return value


def to_dataclass(cfg: Any, schema: type = Config) -> Any:
    """Build the dataclass ``schema`` from a (validated) mapping, recursively."""
    if isinstance(cfg, schema):
        return cfg
    kwargs = {}
    for f in dataclasses.fields(schema):
        value = cfg[f.name] if isinstance(cfg, Mapping) else getattr(cfg, f.name)
        if dataclasses.is_dataclass(f.default_factory() if f.default_factory is not
                                    dataclasses.MISSING else None):
            sub = f.default_factory().__class__
            value = to_dataclass(value, sub)
        elif isinstance(value, (list, tuple)) or type(value).__name__ == "ListConfig":
            value = list(value)
        kwargs[f.name] = value
    return schema(**kwargs)
