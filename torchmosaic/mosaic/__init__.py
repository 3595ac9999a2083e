"""MOSAIC: forward/inverse model pairs and the responsibility mixer (paper sec. 3.2.3, 3.3).

The package follows the data flow:

- :mod:`~torchmosaic.mosaic.models`: :class:`ForwardModel`, :class:`InverseModel` and
  :class:`InternalModel` (one module), and their fitting by EM (``fit_*``);
- :mod:`~torchmosaic.mosaic.mixer`: :class:`MosaicMixer`, the responsibility-weighted blend
  (eqs. 13-14, Algorithm 2), batched in torch (``forward``) and online (``step``), and
  gradient fine-tuning (:func:`fine_tune`);
- :mod:`~torchmosaic.mosaic.online`: the online step's precomputed quadratic forms (numpy);
- :mod:`~torchmosaic.mosaic.heldout`: :class:`Sequences`, :func:`rollout` and the action
  RMSE of the held-out evaluation.

Every part works for ``d_s >= 1`` state and ``d_a >= 1`` action channels, the column layout
of :class:`torchmosaic.task.Task` (the bottle: ``d_s = 1``, ``d_a = 2``).
"""

from torchmosaic.mosaic.heldout import Sequences, action_rmse, rollout, sequence_rmse
from torchmosaic.mosaic.mixer import (
    DESIRED,
    FILTER_DOMAINS,
    LOG_LIKELIHOOD_FLOOR,
    MixerOutput,
    MosaicMixer,
    fine_tune,
)
from torchmosaic.mosaic.models import (
    PROGRESS_ONSET,
    ForwardModel,
    InternalModel,
    InverseModel,
    fit_forward_model,
    fit_internal_model,
    fit_inverse_model,
)

__all__ = [
    "ForwardModel",
    "InverseModel",
    "InternalModel",
    "MosaicMixer",
    "MixerOutput",
    "Sequences",
    "fit_forward_model",
    "fit_inverse_model",
    "fit_internal_model",
    "fine_tune",
    "action_rmse",
    "sequence_rmse",
    "rollout",
    "LOG_LIKELIHOOD_FLOOR",
    "PROGRESS_ONSET",
    "FILTER_DOMAINS",
    "DESIRED",
]
