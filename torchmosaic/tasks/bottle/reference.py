"""What the bottle's robot evaluation compares with, computed at training time and stored in
the checkpoint (the robot reads it back; it never rebuilds the training data)."""

from __future__ import annotations

import torch

__all__ = ["robot_reference", "log_likelihood_threshold", "joint_log_likelihood"]


def robot_reference(demos, labels, train_indices, single, cluster) -> dict:
    """What the robot metrics compare with, from the training run (stored in its checkpoint).

    Parameters
    ----------
    demos : DemoSet
        The demonstrations the run learned from.
    labels : sequence of int
        The clustering's module (0-based) of every segment of ``demos``.
    train_indices : sequence of int
        The segments the models were trained on.
    single : MosaicMixer
        The one-module baseline (its forward model saw every training segment).
    cluster : mapping or ClusterConfig
        The clustering's settings (``method``, ``gamma``, ``normalize``).

    Returns
    -------
    dict
        ``threshold``: the single forward model's 0.1 % log-likelihood quantile on its
        training rows (:func:`~torchmosaic.robot.metrics.out_of_data_share`);
        ``feature_scale``: the clustering's feature scale; ``distance``: its soft-DTW
        settings; ``expected``: setup -> cycle -> module of the human's segments (the
        clustering's labels, the majority over repetitions); ``series`` and ``labels``: the
        scaled segment series and their modules, to place an untrained bottle's human
        cycles in the nearest cluster.
    """
    def get(key):
        return cluster[key] if isinstance(cluster, dict) else getattr(cluster, key)

    labels = [int(v) for v in labels]
    if len(labels) != len(demos):
        raise ValueError(f"{len(labels)} cluster labels for {len(demos)} segments")
    by_setup: dict[str, dict[int, list[int]]] = {}
    for segment, label in zip(demos.segments, labels):
        by_setup.setdefault(segment.setup, {}).setdefault(int(segment.cycle), []).append(label)
    expected = {setup: {str(c): max(set(v), key=v.count) for c, v in cycles.items()}
                for setup, cycles in by_setup.items()}
    return {"threshold": log_likelihood_threshold(single, demos.forward_data(train_indices)),
            "feature_scale": [float(v) for v in demos.feature_scale],
            "distance": {"method": get("method"), "gamma": float(get("gamma")),
                         "normalize": get("normalize")},
            "expected": expected, "n_cycles": int(max(s.cycle for s in demos.segments)),
            "series": [s.clone() for s in demos.series()], "labels": labels}


def log_likelihood_threshold(single, forward_rows: torch.Tensor, quantile: float = 0.001) -> float:
    """The ``quantile`` of the single forward model's log-likelihood on its training rows.

    Parameters
    ----------
    single : MosaicMixer
        The one-module baseline (its forward model saw all training data).
    forward_rows : Tensor, shape (N, 4)
        Training rows ``(s_t, s_{t-1}, torque_{t-1}, grip_{t-1})``.
    """
    rows = torch.as_tensor(forward_rows, dtype=torch.float64)
    return float(torch.quantile(joint_log_likelihood(single, rows), quantile))


def joint_log_likelihood(single, rows: torch.Tensor) -> torch.Tensor:
    """``log p(s_t, s_{t-1}, a_{t-1})`` of the single forward model (eq. 13's joint density,
    whatever the mixer's ``responsibility`` option), rows ``(s_t, s_{t-1}, torque, grip)``."""
    forward_model = single.internal_models[0].forward_model
    with torch.no_grad():
        return forward_model.log_likelihood(rows[:, 0], rows[:, 1], rows[:, 2:4])
