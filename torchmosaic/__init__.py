"""torchmosaic: learn a modular (MOSAIC) manipulation strategy from human demonstrations.

The pipeline, one layer per module (lower layers never import higher ones)::

    torchmosaic.data        raw sensor streams -> 100 Hz turning segments (DemoSet)
    torchmosaic.dtw         soft-DTW, DTW, pairwise distance matrices, barycenters
    torchmosaic.cluster     Algorithm 1 (threshold agglomerative clustering)
    torchmosaic.gmm         GaussianMixture (EM or gradient), GMR, BIC selection
    torchmosaic.mosaic      forward/inverse module pairs and the MOSAIC mixer
    torchmosaic.robot       the KUKA iiwa bottle-cap loop in MuJoCo (imported on demand)

Entry points: ``python -m torchmosaic.train``, ``python -m torchmosaic.evaluate``,
``python -m torchmosaic.play`` and ``python -m torchmosaic.data.synthesize``.

Exact DTW is ``torchmosaic.dtw.dtw``; it is not re-exported here, so that the name
``torchmosaic.dtw`` stays the module.
"""

from torchmosaic._version import __version__
from torchmosaic.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_controllers,
    save_checkpoint,
)
from torchmosaic.cluster import (
    Clustering,
    adjusted_rand_index,
    agglomerative,
    threshold_from_groups,
)
from torchmosaic.data import BOTTLE, DemoSet, RecordingError, Segment, preprocess, read_dataset
from torchmosaic.data.bottle import CAPS, Bottle, Cap, CapFriction, load_bottle
from torchmosaic.dtw import barycenter, pairwise, soft_dtw, soft_dtw_divergence
from torchmosaic.gmm import GaussianMixture, GaussianMixtureRegression, select_n_components
from torchmosaic.mosaic import ForwardModel, InternalModel, InverseModel, MosaicMixer
from torchmosaic.task import Task

__all__ = [
    "__version__",
    "Bottle", "Cap", "CAPS", "CapFriction", "load_bottle",
    "DemoSet", "Segment", "RecordingError", "synthesize", "preprocess", "read_dataset",
    "soft_dtw", "soft_dtw_divergence", "pairwise", "barycenter",
    "Clustering", "agglomerative", "threshold_from_groups", "adjusted_rand_index",
    "GaussianMixture", "GaussianMixtureRegression", "select_n_components",
    "Task", "BOTTLE",
    "ForwardModel", "InverseModel", "InternalModel", "MosaicMixer",
    "CheckpointError", "save_checkpoint", "load_checkpoint", "load_controllers",
]


def __getattr__(name):
    # ``synthesize`` is resolved on first use, so that ``python -m torchmosaic.data.synthesize``
    # does not find its own module imported already (runpy warns about that).
    if name == "synthesize":
        from torchmosaic import data

        return data.synthesize
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
