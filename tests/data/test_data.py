"""Demonstrations: the synthetic demonstrator, the recording format and the preprocessing.

Everything runs the real generator (no fixture bypasses it) and checks the pipeline against
the generator's ground truth (truth.csv), never against the pipeline's own earlier output.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torchmosaic.cluster import adjusted_rand_index, agglomerative, threshold_from_groups
from torchmosaic.data import (
    DEFAULT_SETUPS,
    DemoSet,
    Recording,
    Segment,
    preprocess,
    read_dataset,
    read_recording,
    synthesize,
    write_dataset,
    write_recording,
)
from torchmosaic.data.bottle import CAPS, load_bottle
from torchmosaic.data.recording import TACTILE_COLUMNS
from torchmosaic.data.synthesize import main as synthesize_main
from torchmosaic.dtw import pairwise


@pytest.fixture(scope="module")
def recordings():
    return synthesize(seed=0)


@pytest.fixture(scope="module")
def demos(recordings):
    return preprocess(recordings)


@pytest.fixture(scope="module")
def distances(demos):
    return pairwise(demos.series(), normalize="path")  # default method ("divergence")


def table2_labels(demos: DemoSet) -> torch.Tensor:
    """The paper's Table 2, written from the labels only (setup and phase): the calibration
    target of the bottle parameters (docs/calibration.md)."""
    out = []
    for s in demos:
        if s.setup == "b4c3" and s.phase == 1:
            out.append(0)  # cluster A: phase I of the adhesive bottle
        elif (s.phase == 1 and s.bottle != "b1") or (s.setup == "b4c3" and s.phase == 2):
            out.append(1)  # cluster B: phase I of b2/b3, phase II of b4
        else:
            out.append(2)  # cluster C: phase I of b1, phase II of b1-b3
    return torch.tensor(out)


def cluster_chain(demos: DemoSet, distances=None):
    d = pairwise(demos.series(), normalize="path") if distances is None else distances
    threshold = threshold_from_groups(d, demos.groups(), margin=0.10)
    return agglomerative(d, threshold), threshold


# -- the default data set ------------------------------------------------------------------

def test_default_set_has_the_papers_84_segments(recordings, demos):
    assert len(recordings) == 21
    assert [r.setup for r in recordings] == [s for s in DEFAULT_SETUPS for _ in range(3)]
    assert len(demos) == 84
    assert isinstance(demos[0], Segment)
    labels = set(demos.labels)
    assert labels == {f"{s}_{c}" for s in DEFAULT_SETUPS for c in range(1, 5)}
    for s in demos:
        assert s.label == f"{s.setup}_{s.cycle}"
        assert s.setup == s.bottle + s.cap
        assert s.phase == (1 if s.cycle == 1 else 2)
        assert 1 <= s.repetition <= 3
        for x in (s.t, s.angle, s.torque, s.grip):
            assert x.dtype == torch.float64 and x.ndim == 1 and x.numel() == len(s)
        assert torch.allclose(torch.diff(s.t), torch.full((len(s) - 1,), 0.01, dtype=torch.float64), atol=1e-9)
        assert abs(s.angle[0].item()) < 1e-12  # displacement since the start of the cycle
        assert s.angle[-1].item() > math.radians(60)  # one wrist stroke, + opening
    # the cycle offsets accumulate
    first = [s for s in demos if s.setup == "b2c3" and s.repetition == 1]
    offsets = [s.angle_offset for s in first]
    assert offsets == sorted(offsets) and offsets[0] < 0.05
    groups = demos.groups()
    assert groups.shape == (84,) and groups.dtype == torch.long
    assert len(groups.unique()) == 28
    for g in groups.unique():
        members = [demos[i] for i in torch.nonzero(groups == g).flatten().tolist()]
        assert len({(m.setup, m.cycle) for m in members}) == 1 and len(members) == 3


def test_phase_one_is_much_harder_and_b4_the_hardest(demos):
    def peak(setup, phase):
        return np.mean([s.torque.max().item() for s in demos if s.setup == setup and
                        s.phase == phase])
    for setup in ("b2c1", "b2c2", "b2c3", "b2c4", "b3c3", "b4c3"):
        assert peak(setup, 1) > 2.0 * peak(setup, 2), setup
    phase1 = {setup: peak(setup, 1) for setup in DEFAULT_SETUPS}
    assert max(phase1, key=phase1.get) == "b4c3"


def test_smaller_caps_are_gripped_harder(demos):
    """Grip regulation over the slip limit mu F r: the same bottle needs more grip on c1."""
    grips = [np.mean([s.grip.max().item() for s in demos if s.setup == f"b2{c}" and
                      s.phase == 1]) for c in ("c1", "c2", "c3", "c4")]
    assert grips == sorted(grips, reverse=True)
    # and the grip kept the torque inside the slip limit with a margin, on every segment
    for s in demos:
        cap = CAPS[s.cap]
        limit = cap.finger_friction * s.grip * cap.radius
        turning = s.torque > 0.05
        assert bool(torch.all(s.torque[turning] < limit[turning])), s.label


def test_recovered_signals_match_truth(recordings, demos):
    """Synchronisation, angle, torque and grip against the generator's own truth.csv."""
    for rec in recordings:
        segs = [s for s in demos if s.source == rec.name]
        assert len(segs) == 4
        truth = rec.truth
        t = np.concatenate([s.t.numpy() for s in segs])
        got = {
            "angle": np.concatenate([(s.angle + s.angle_offset).numpy() for s in segs]),
            "torque": np.concatenate([s.torque.numpy() for s in segs]),
            "grip": np.concatenate([s.grip.numpy() for s in segs]),
        }
        want = {k: np.interp(t, truth["time"], truth[k]) for k in got}
        rmse = {k: float(np.sqrt(np.mean((got[k] - want[k]) ** 2))) for k in got}
        assert math.degrees(rmse["angle"]) < 1.0, (rec.name, rmse)
        assert rmse["torque"] < 0.03 * truth["torque"].max(), (rec.name, rmse)
        assert rmse["grip"] < 0.03 * truth["grip"].max(), (rec.name, rmse)


def test_raw_streams_look_like_three_unsynchronised_rigs(recordings):
    rec = recordings[0]
    rates = {}
    for name in ("ft", "mocap", "tactile"):
        time = rec.channel(name)["time"]
        assert np.all(np.diff(time) > 0)
        rates[name] = 1.0 / np.median(np.diff(time))
    assert 900 < rates["ft"] < 1100 and 110 < rates["mocap"] < 130
    assert 90 < rates["tactile"] < 110
    starts = [rec.channel(n)["time"][0] for n in ("ft", "mocap", "tactile")]
    assert max(starts) - min(starts) > 1.0  # each on its own clock
    steps = np.diff(rec.mocap["time"])
    assert steps.max() > 1.8 / 120  # dropped frames
    assert np.std(np.diff(rec.tactile["time"])) > 1e-4  # irregular sampling (jitter)
    # rotation matrices stay orthonormal
    r = np.stack([rec.mocap[f"r{i}{j}"] for i in range(3) for j in range(3)], -1).reshape(-1, 3, 3)
    assert np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-9)
    # the F/T range (Mini45, 5 N·m) covers b4's seal: no sample sits at the clip level
    for r_ in recordings:
        assert np.abs(r_.ft["torque_z"]).max() < 4.9
    # only the grasp's patches carry pressure, and fewer of them on a small cap
    used = {r_.cap: len(r_.meta["used_patches"]) for r_ in recordings}
    assert used["c1"] < used["c2"] < used["c3"] < used["c4"]
    for r_ in recordings:
        idle = [c for c in TACTILE_COLUMNS if c not in r_.meta["used_patches"]
                and c != "front_index_distal"]  # the tapping fingertip
        assert max(r_.tactile[c].max() for c in idle) < 6.0  # rest level + noise, kPa


def test_repetitions_look_like_a_person_not_copies(recordings):
    by_setup = {}
    for r in recordings:
        by_setup.setdefault(r.setup, []).append(r)
    for reps in by_setup.values():
        seals = [r.meta["physics"]["seal_torque"] for r in reps]
        peaks = [r.truth["torque"].max() for r in reps]
        durations = [r.truth["time"][-1] for r in reps]
        assert len(set(np.round(seals, 6))) == 3
        assert np.ptp(peaks) > 0.01 * np.mean(peaks)
        assert np.ptp(durations) > 0.05
    # 4-6 turning cycles to open, as in the paper
    for r in recordings:
        contact = r.truth["grip"] > 1.0
        n_cycles = int(np.sum(np.diff(contact.astype(int)) == 1))
        assert 4 <= n_cycles <= 6, (r.name, n_cycles)


def test_synthesis_is_reproducible_and_seeded():
    a = synthesize(["b2c3"], repetitions=1, seed=5)[0]
    b = synthesize(["b2c3"], repetitions=1, seed=5)[0]
    c = synthesize(["b2c3"], repetitions=1, seed=6)[0]
    assert a.equals(b)
    assert not a.equals(c)


def test_bottles_keep_their_order_of_difficulty():
    seals = [load_bottle(b).seal_torque for b in ("b1", "b2", "b3", "b4")]
    assert seals == sorted(seals)
    assert load_bottle("b2").seal_torque < load_bottle("b5").seal_torque < \
        load_bottle("b3").seal_torque < load_bottle("b6").seal_torque < load_bottle("b4").seal_torque


# -- DemoSet views -------------------------------------------------------------------------

def test_series_forward_and_inverse_data(demos):
    series = demos.series()
    assert len(series) == 84
    scale = demos.feature_scale
    assert scale.shape == (3,)
    s0 = demos[0]
    assert torch.equal(series[0], torch.stack([s0.angle, s0.torque, s0.grip], -1) / scale)
    assert [x.shape[0] for x in demos.series([3, 5])] == [len(demos[3]), len(demos[5])]

    fwd = demos.forward_data()
    assert fwd.shape == (sum(len(s) - 1 for s in demos), 4)
    assert torch.equal(fwd[0], torch.stack([s0.angle[1], s0.angle[0], s0.torque[0], s0.grip[0]]))
    inv = demos.inverse_data([1])
    s1 = demos[1]
    assert inv.shape == (len(s1) - 2, 6)
    k = 7
    assert torch.equal(inv[k - 1], torch.stack([s1.angle[k], s1.angle[k + 1], s1.torque[k - 1],
                                                s1.grip[k - 1], s1.torque[k], s1.grip[k]]))
    # rows never cross segments: the first forward row of segment 1 starts it afresh
    n0 = len(s0) - 1
    assert torch.equal(fwd[n0, 1], s1.angle[0])


def test_subset_and_select(demos):
    sub = demos.subset([0, 4, 8])
    assert len(sub) == 3 and sub.labels == [demos[i].label for i in (0, 4, 8)]
    assert torch.equal(sub.feature_scale, demos.feature_scale)
    b4 = demos.select(setups=["b4c3"], phases=[1])
    assert len(b4) == 3 and all(s.label == "b4c3_1" for s in b4)
    reps = demos.select(repetitions=[1, 2])
    assert len(reps) == 56 and {s.repetition for s in reps} == {1, 2}
    assert len(demos.select(phases=2)) == 63


# -- the on-disk format ----------------------------------------------------------------------

def test_round_trip_is_lossless(recordings, tmp_path):
    folders = write_dataset(recordings[:4], tmp_path / "set")
    assert [f.name for f in folders] == ["b1c3_r1", "b1c3_r2", "b1c3_r3", "b2c1_r1"]
    back = read_dataset(tmp_path / "set")
    assert len(back) == 4
    for a, b in zip(recordings[:4], back):
        assert a.equals(b)
        for name in ("ft", "mocap", "tactile", "truth"):
            for col, values in getattr(a, name).items():
                assert np.array_equal(values, getattr(b, name)[col])  # bit for bit
    one = read_recording(write_recording(recordings[5], tmp_path / "one"))
    assert one.equals(recordings[5]) and one.source == str(tmp_path / "one")
    assert not list((tmp_path / "set").rglob("*.tmp"))  # atomic writes leave no temp files
    # the folder read back preprocesses to the same segments as the in-memory recordings
    a, b = preprocess(recordings[:3]), preprocess(back[:3])
    assert all(torch.equal(x.torque, y.torque) for x, y in zip(a, b))


def test_command_line_writes_a_data_set(tmp_path, capsys):
    code = synthesize_main([f"out={tmp_path / 'cli'}", "seed=3", "setups=b2c2,b4c3",
                            "repetitions=1"])
    assert code == 0
    back = read_dataset(tmp_path / "cli")
    assert [r.setup for r in back] == ["b2c2", "b4c3"]
    assert back[1].equals(synthesize(["b2c2", "b4c3"], repetitions=1, seed=3)[1])
    assert "wrote 2 demonstrations" in capsys.readouterr().out
    assert synthesize_main(["seed=3"]) == 2  # out= is required
    assert synthesize_main(["out=x", "bogus=1"]) == 2


# -- the clustering chain (paper sec. 4.3.1, Table 2) ---------------------------------------
# The bottle parameters were calibrated so that this chain reproduces Table 2 (see
# docs/calibration.md; with the sourced values it finds 4-5 clusters). These tests check that
# the calibrated demonstrator keeps reproducing it, not that Table 2 emerges from the physics.

# calibration: Table 2 (3 / 24 / 57, ARI 1) on seed 0, what docs/calibration.md tuned to
@pytest.mark.calibration
def test_calibrated_bottles_reproduce_table2(demos, distances):
    clustering, threshold = cluster_chain(demos, distances)
    assert threshold > 0
    assert clustering.n_clusters == 3
    truth = table2_labels(demos)
    assert adjusted_rand_index(clustering.labels, truth) == pytest.approx(1.0)
    sizes = sorted(torch.bincount(clustering.labels).tolist())
    assert sizes == [3, 24, 57]  # the paper's 3 / 24 / 57 time series


# calibration: cap size < bottle in DTW distance, from the grip scale (docs/calibration.md)
@pytest.mark.calibration
def test_cap_size_matters_less_than_friction(demos, distances):
    """Paper sec. 4.3.1: the cap size plays a less important role than the bottle."""
    def mean_between(pairs, phase):
        values = []
        for a, b in pairs:
            ia = [i for i, s in enumerate(demos) if s.setup == a and s.phase == phase]
            ib = [i for i, s in enumerate(demos) if s.setup == b and s.phase == phase]
            values.append(distances[ia][:, ib].mean().item())
        return np.mean(values)
    caps = [(f"b2{x}", f"b2{y}") for x in ("c1", "c2", "c3", "c4")
            for y in ("c1", "c2", "c3", "c4") if x < y]
    # b1-b3 only: the adhesive b4 would make the friction effect trivially larger
    bottles = [(f"{x}c3", f"{y}c3") for x in ("b1", "b2", "b3")
               for y in ("b1", "b2", "b3") if x < y]
    for phase in (1, 2):
        assert mean_between(caps, phase) < 0.5 * mean_between(bottles, phase)


# calibration: Table 2 on >= 9 of seeds 0-9, what docs/calibration.md tuned the bottles to
@pytest.mark.calibration
@pytest.mark.slow
def test_calibrated_table2_holds_across_seeds():
    hits = 0
    for seed in range(10):
        demos = preprocess(synthesize(seed=seed))
        clustering, _ = cluster_chain(demos)
        ari = adjusted_rand_index(clustering.labels, table2_labels(demos))
        hits += clustering.n_clusters == 3 and ari == pytest.approx(1.0)
    assert hits >= 9, hits


def test_recording_is_a_plain_dataclass(recordings):
    rec = recordings[0]
    assert isinstance(rec, Recording)
    assert rec.setup == "b1c3" and rec.bottle == "b1" and rec.cap == "c3"
    assert rec.repetition == 1 and rec.name == "b1c3_r1"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DemoSet([], feature_scale=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="feature_scale"):
        DemoSet([], feature_scale=(1.0, 0.0, 1.0))
