"""Bad episodes and labels given to the Task API: each error names the episode (its index and
name), the channel and sample where it applies, and the fix in Python terms, before any
DTW or EM runs (issue 21, item 4). And a held-out episode is never trained on (item 1)."""

from __future__ import annotations

import re

import pytest
import torch

import torchmosaic.pipeline as pipeline
from torchmosaic.config import ClusterConfig, ModelConfig
from torchmosaic.pipeline import discover_modules, fit_modules
from torchmosaic.task import Task, check_heldout_split

TASK = Task("reach", ("x", "y"), ("vx",))
NAMES = ["first", "second", "third", "fourth"]
MODEL = ModelConfig(selection="bic", forward_candidates=[1], inverse_candidates=[1],
                    single_candidates=[1], max_iter=5)
CLUSTER = ClusterConfig(threshold=1.0, reference="medoid")
# a command-line key (``cluster.threshold=...``, ``data.heldout_repetitions``) in a message
CLI_KEY = re.compile(r"\b(data|cluster|model|mixer|task)\.\w+")


def _episodes(n: int = 4, length: int = 12) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(0)
    return [(torch.randn(length, 2, generator=g, dtype=torch.float64),
             torch.randn(length, 1, generator=g, dtype=torch.float64)) for _ in range(n)]


@pytest.fixture
def no_fitting(monkeypatch):
    """Fail the test if any model is fitted: the checks come first."""
    def fit(*args, **kwargs):
        raise AssertionError("a model was fitted before the bad input was reported")

    monkeypatch.setattr(pipeline, "fit_internal_model", fit)


@pytest.mark.parametrize("length", [1, 2])
def test_an_episode_shorter_than_3_samples_is_named_at_the_start(length, no_fitting):
    episodes = _episodes()
    episodes[2] = (episodes[2][0][:length], episodes[2][1][:length])
    for call in (lambda: fit_modules(episodes, [0, 0, 1, 1], TASK, MODEL, names=NAMES),
                 lambda: discover_modules(episodes, TASK, CLUSTER, names=NAMES)):
        with pytest.raises(ValueError) as info:
            call()
        message = str(info.value)
        assert "episode 2 ('third')" in message
        assert f"has {length} sample(s)" in message and "at least 3" in message
        assert not CLI_KEY.search(message), message


@pytest.mark.parametrize("where, bad, channel", [
    ("states", float("nan"), "'y' (column 1)"),
    ("actions", float("inf"), "'vx' (column 0)"),
])
def test_a_nan_or_inf_names_the_episode_the_channel_and_the_sample(where, bad, channel,
                                                                  no_fitting):
    episodes = _episodes()
    states, actions = (x.clone() for x in episodes[1])
    column = 1 if where == "states" else 0
    (states if where == "states" else actions)[7, column] = bad
    (states if where == "states" else actions)[9, column] = bad
    episodes[1] = (states, actions)
    for call in (lambda: discover_modules(episodes, TASK, CLUSTER, names=NAMES),
                 lambda: fit_modules(episodes, [0, 0, 1, 1], TASK, MODEL, names=NAMES)):
        with pytest.raises(ValueError) as info:
            call()
        message = str(info.value)
        assert "episode 1 ('second')" in message
        assert f"{where} channel {channel}" in message
        assert f"is {bad} at sample 7" in message and "1 more non-finite" in message
        assert "DTW" not in message and "dtw" not in message


def test_shape_errors_name_the_episode(no_fitting):
    episodes = _episodes()
    episodes[3] = (torch.zeros(12, 3, dtype=torch.float64), episodes[3][1])
    with pytest.raises(ValueError, match=r"episode 3 \('fourth'\): states must have shape "
                                         r"\(T, 2\).*got \(12, 3\)"):
        fit_modules(episodes, [0, 0, 1, 1], TASK, MODEL, names=NAMES)
    episodes[3] = (episodes[0][0], episodes[0][1][:11])
    with pytest.raises(ValueError, match=r"episode 3 has 12 states but 11 actions"):
        fit_modules(episodes, [0, 0, 1, 1], TASK, MODEL)     # no names: the index


def test_labels_with_a_gap_are_rejected_before_any_fitting(no_fitting):
    episodes = _episodes()
    with pytest.raises(ValueError) as info:
        fit_modules(episodes, [0, 0, 2, 2], TASK, MODEL, names=NAMES)
    message = str(info.value)
    assert "labels hold [0, 2]: cluster 1 has no episode" in message
    assert "0 .. K-1" in message and "torch.unique(labels, return_inverse=True)" in message
    assert not CLI_KEY.search(message) and "held out" not in message, message


def test_a_cluster_without_a_training_episode_is_rejected_before_any_fitting(no_fitting):
    episodes = _episodes()
    with pytest.raises(ValueError) as info:
        fit_modules(episodes, [0, 0, 1, 1], TASK, MODEL, train_indices=[0, 1],
                         names=NAMES)
    message = str(info.value)
    assert "no episode of cluster 1 is in train_indices" in message
    assert "2 ('third'), 3 ('fourth')" in message
    assert not CLI_KEY.search(message), message


@pytest.mark.parametrize("labels, expected", [
    ([0, 0, 1], r"labels has shape \(3,\) for 4 episodes"),
    ([0, 0.5, 1, 1], r"integer cluster indices, got 0.5 for episode 1 \('second'\)"),
    ([0, 0, -1, 1], r"episode 2 \('third'\) has label -1"),
])
def test_other_bad_labels_name_the_episode(labels, expected, no_fitting):
    with pytest.raises(ValueError, match=expected):
        fit_modules(_episodes(), labels, TASK, MODEL, names=NAMES)


def test_names_must_match_the_episodes():
    with pytest.raises(ValueError, match="names has 2 entries for 4 episodes"):
        TASK.episodes(_episodes(), names=["a", "b"])


# -- held out is never trained on ---------------------------------------------------------

def test_a_held_out_episode_is_never_in_the_training_set():
    episodes = _episodes()
    check_heldout_split(episodes, [0, 1, 2], [3], NAMES)           # a clean split passes
    with pytest.raises(ValueError, match=r"episode 2 \('third'\) is both held out and in "
                                         "the training set"):
        check_heldout_split(episodes, [0, 1, 2], [2, 3], NAMES)
    copy = [episodes[0], episodes[1], episodes[2],
            (episodes[1][0].clone(), episodes[1][1].clone())]     # episode 3 copies 1
    with pytest.raises(ValueError, match=r"held-out episode 3 \('fourth'\) is a copy of "
                                         r"training episode 1 \('second'\)"):
        check_heldout_split(copy, [0, 1, 2], [3], NAMES)
    # equal states, different actions: not a copy
    near = copy[:3] + [(episodes[1][0].clone(), episodes[1][1] + 1e-9)]
    check_heldout_split(near, [0, 1, 2], [3], NAMES)


def test_the_bottle_split_rejects_a_copied_recording():
    from torchmosaic.data import RecordingError
    from torchmosaic.data.preprocess import DemoSet, Segment
    from torchmosaic.tasks.bottle.demonstrations import split_repetitions

    g = torch.Generator().manual_seed(0)

    def segment(repetition, source, values=None):
        values = [torch.randn(9, generator=g) for _ in range(3)] if values is None else values
        return Segment("b1c3_1", "b1c3", "b1", "c3", repetition, 1, 1,
                       torch.arange(9) / 100.0, *values, source=source)

    first, second = segment(1, "rec_a"), segment(2, "rec_b")
    train, test = split_repetitions(DemoSet([first, second]), [2])
    assert (train, test) == ([0], [1])
    # the folder holds rec_a twice, the copy's metadata saying repetition 2
    copy = segment(2, "rec_a copy", [first.angle, first.torque, first.grip])
    with pytest.raises(RecordingError) as info:
        split_repetitions(DemoSet([first, second, copy]), [2])
    assert "held-out episode 2 ('b1c3_1 r2 from rec_a copy') is a copy of training " \
           "episode 0 ('b1c3_1 r1 from rec_a')" in str(info.value)
    assert info.value.fix == "remove the copy from data.folder"


def test_the_bottle_app_reports_a_cluster_of_held_out_segments_in_its_own_keys(monkeypatch,
                                                                              no_fitting):
    """learn(): the same check in the command line's words (data.heldout_repetitions),
    before any model is fitted; a threshold below every distance leaves each segment its
    own cluster, so the held-out ones have nothing to train on."""
    from torchmosaic.config import Config, ConfigError
    from torchmosaic.data.preprocess import DemoSet, Segment

    g = torch.Generator().manual_seed(1)
    segments = [Segment("b1c3_1", "b1c3", "b1", "c3", rep, 1, 1, torch.arange(12) / 100.0,
                        *(torch.randn(12, generator=g, dtype=torch.float64) for _ in range(3)))
                for rep in (1, 2, 3)]
    from torchmosaic.tasks import learn_from_config
    from torchmosaic.tasks.bottle import demonstrations

    monkeypatch.setattr(demonstrations, "load_demonstrations",
                        lambda data, progress=False: (DemoSet(segments), "memory"))
    cfg = Config()
    cfg.cluster.threshold = 1e-9
    with pytest.raises(ConfigError) as info:
        learn_from_config(cfg, progress=False)
    assert info.value.key == "data.heldout_repetitions"
    assert "cluster 3 of the clustering holds only held-out segments (['b1c3_1 r3'])" \
        in str(info.value)
