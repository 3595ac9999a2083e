"""Bad recordings: each problem gets a RecordingError naming folder, file and column."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest

from torchmosaic.data import (
    RecordingError,
    preprocess,
    read_dataset,
    read_recording,
    synthesize,
    write_dataset,
    write_recording,
)


@pytest.fixture(scope="module")
def clean():
    return synthesize(["b2c3"], repetitions=3, seed=11)


def broken(rec, name=None):
    """A deep copy with a recognisable source name."""
    out = copy.deepcopy(rec)
    out.source = name or f"bad/{rec.name}"
    return out


def test_recording_error_is_a_value_error():
    assert issubclass(RecordingError, ValueError)
    exc = RecordingError("boom", folder="f", file="ft.csv", column="force_z")
    assert str(exc) == "folder f, file ft.csv, column 'force_z': boom"
    assert (exc.folder, exc.file, exc.column, exc.errors) == ("f", "ft.csv", "force_z", [exc])


def test_missing_channel_file(clean, tmp_path):
    folder = write_recording(clean[0], tmp_path / "rec")
    (folder / "mocap.csv").unlink()
    with pytest.raises(RecordingError, match="missing channel file") as info:
        read_recording(folder)
    assert info.value.file == "mocap.csv" and str(folder) in str(info.value)
    # an in-memory recording without a channel fails the same way in preprocess
    rec = broken(clean[0])
    rec.tactile = None
    with pytest.raises(RecordingError, match=r"file tactile\.csv: missing channel file"):
        preprocess([rec])


def test_missing_column_and_unparsable_value(clean, tmp_path):
    folder = write_recording(clean[0], tmp_path / "rec")
    text = (folder / "ft.csv").read_text().splitlines()
    header = text[0].replace("torque_z", "tz")
    (folder / "ft.csv").write_text("\n".join([header] + text[1:]) + "\n")
    with pytest.raises(RecordingError, match=r"file ft\.csv, column 'torque_z': missing column"):
        read_recording(folder)
    rows = text[:5] + ["1.0,abc,0.0"] + text[5:]
    (folder / "ft.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=r"column 'torque_z': line 6: 'abc' is not a number"):
        read_recording(folder)


def test_too_few_tap_pulses(clean):
    rec = broken(clean[0])
    time, force = rec.ft["time"], rec.ft["force_z"].copy()
    # erase the first tap: everything before the second one back to the rest level
    rest = np.median(force[time < time[0] + 0.3])
    pulses = _tap_times(time, force)
    erase = time < (pulses[0] + pulses[1]) / 2
    force[erase] = np.random.default_rng(0).normal(rest, 0.06, erase.sum())  # rest + noise
    rec.ft["force_z"] = force
    with pytest.raises(RecordingError) as info:
        preprocess([rec])
    message = str(info.value)
    assert "file ft.csv" in message and "column 'force_z'" in message
    assert re.search(r"found 2 synchronisation tap pulse\(s\).*need 3", message)
    assert rec.name in message


def _tap_times(time, force):
    from torchmosaic.data.preprocess import detect_pulses

    found = detect_pulses(time, force)
    assert found.size == 3
    return found


def test_nan_runs_are_named(clean):
    rec = broken(clean[0])
    column = rec.meta["used_patches"][0]
    values = rec.tactile[column].copy()
    values[500:520] = np.nan
    values[900] = np.inf
    rec.tactile[column] = values
    with pytest.raises(RecordingError) as info:
        preprocess([rec])
    message = str(info.value)
    assert f"file tactile.csv, column '{column}'" in message
    assert "21 NaN/inf value(s) in 2 run(s), at line(s) 502-521, 902" in message


def test_time_going_backwards(clean, tmp_path):
    rec = broken(clean[0])
    time = rec.mocap["time"].copy()
    time[100], time[101] = time[101], time[100]
    rec.mocap["time"] = time
    with pytest.raises(RecordingError, match=r"file mocap\.csv, column 'time': time stamps go "
                                             r"backwards or repeat at line 103"):
        preprocess([rec])
    # the same through the files
    folder = write_recording(rec, tmp_path / "rec")
    with pytest.raises(RecordingError, match=re.escape(f"folder {folder}, file mocap.csv")):
        preprocess([read_recording(folder)])


def test_no_contact_means_no_cycles(clean):
    rec = broken(clean[0])
    for column in rec.meta["used_patches"]:
        values = rec.tactile[column]
        # keep the taps (they synchronise) but no grasp: nothing after the last tap
        rec.tactile[column] = np.where(np.arange(values.size) > 300, np.median(values[:20]),
                                       values)
    with pytest.raises(RecordingError, match="no contact: the grip force never exceeds") as info:
        preprocess([rec])
    assert info.value.file == "tactile.csv"
    assert rec.meta["used_patches"][0] in info.value.column


def test_fewer_cycles_than_asked(clean):
    rec = broken(clean[0])
    # stop every channel after about two turning cycles
    grip_time = rec.truth["time"][rec.truth["grip"] > 1.0]
    cut = grip_time[np.flatnonzero(np.diff(grip_time) > 0.1)[1]] + 0.05  # after 2nd release
    for name in ("ft", "mocap", "tactile"):
        table = rec.channel(name)
        # this channel's clock: shift by its own last tap (found by the pipeline)
        from torchmosaic.data.preprocess import detect_pulses

        if name == "ft":
            signal = table["force_z"]
        elif name == "mocap":
            signal = table["hand_z"]
        else:
            patches = np.stack([table[c] for c in table if c != "time"], -1)
            signal = np.max(patches - np.median(patches[:20], axis=0), axis=1)
        zero = detect_pulses(table["time"], signal)[-1]
        keep = table["time"] < zero + cut
        for key in list(table):
            table[key] = table[key][keep]
    with pytest.raises(RecordingError, match=r"found 2 turning cycle\(s\), need n_cycles=4"):
        preprocess([rec])
    assert len(preprocess([rec], n_cycles=2)) == 2


@pytest.mark.parametrize("content, message", [
    ("{not json", "malformed JSON"),
    ("[1, 2]", "must hold a JSON object"),
    (None, "missing field 'cap'"),
    ("repetition", "field 'repetition' must be int"),
    ("setup", "field 'setup' 'b9c3' must be bottle \\+ cap"),
    ("area", "field 'patch_area' must hold positive areas"),
])
def test_malformed_meta(clean, tmp_path, content, message):
    folder = write_recording(clean[0], tmp_path / "rec")
    meta = json.loads((folder / "meta.json").read_text())
    if content is None:
        del meta["cap"]
        text = json.dumps(meta)
    elif content == "repetition":
        meta["repetition"] = "one"
        text = json.dumps(meta)
    elif content == "setup":
        meta["setup"] = "b9c3"
        text = json.dumps(meta)
    elif content == "area":
        meta["patch_area"][meta["used_patches"][0]] = -1.0
        text = json.dumps(meta)
    else:
        text = content
    (folder / "meta.json").write_text(text)
    with pytest.raises(RecordingError, match=message) as info:
        read_recording(folder)
    assert info.value.file == "meta.json" and str(folder) in str(info.value)


def test_all_bad_recordings_are_listed_at_once(clean, tmp_path):
    bad_pulses = broken(clean[1], "bad/pulses")
    bad_pulses.ft["force_z"] = np.zeros_like(bad_pulses.ft["force_z"])
    bad_time = broken(clean[2], "bad/time")
    bad_time.tactile["time"] = bad_time.tactile["time"][::-1].copy()
    with pytest.raises(RecordingError) as info:
        preprocess([clean[0], bad_pulses, bad_time])
    message = str(info.value)
    assert "2 bad recording(s)" in message
    assert "bad/pulses" in message and "bad/time" in message
    assert len(info.value.errors) == 2
    assert "on_error='skip'" in message
    with pytest.warns(UserWarning) as record:
        demos = preprocess([clean[0], bad_pulses, bad_time], on_error="skip")
    warned = " | ".join(str(w.message) for w in record)
    assert "bad/pulses" in warned and "bad/time" in warned and len(record) == 2
    assert len(demos) == 4 and {s.source for s in demos} == {clean[0].name}
    with pytest.raises(ValueError, match="on_error"):
        preprocess([clean[0]], on_error="ignore")


def test_read_dataset_lists_every_bad_folder(clean, tmp_path):
    folders = write_dataset(clean, tmp_path / "set")
    (folders[0] / "ft.csv").unlink()
    (folders[2] / "meta.json").write_text("{")
    with pytest.raises(RecordingError) as info:
        read_dataset(tmp_path / "set")
    message = str(info.value)
    assert "2 bad recording(s)" in message
    assert f"folder {folders[0]}, file ft.csv" in message
    assert f"folder {folders[2]}, file meta.json" in message
    with pytest.warns(UserWarning, match="skipping bad recording"):
        good = read_dataset(tmp_path / "set", on_error="skip")
    assert [r.source for r in good] == [str(folders[1])]
    with pytest.raises(RecordingError, match="data set folder does not exist"):
        read_dataset(tmp_path / "nowhere")


# ---- issue 13: encodings, headers, duplicates, physical ranges -------------------------

def test_latin1_header_names_the_file_and_is_skippable(clean, tmp_path):
    folders = write_dataset(clean, tmp_path / "set")
    path = folders[0] / "ft.csv"
    text = path.read_text(encoding="utf-8").splitlines()
    text[0] += ",temp_°C"
    text[1:] = [line + ",21.5" for line in text[1:]]
    path.write_bytes(("\n".join(text) + "\n").encode("latin-1"))
    with pytest.raises(RecordingError, match="byte 0xb0 is not UTF-8") as info:
        read_recording(folders[0])
    assert info.value.file == "ft.csv" and str(folders[0]) in str(info.value)
    assert "line 1" in str(info.value) and "'°'" in str(info.value)
    with pytest.warns(UserWarning, match="not UTF-8"):
        good = read_dataset(tmp_path / "set", on_error="skip")
    assert [r.source for r in good] == [str(f) for f in folders[1:]]


@pytest.mark.parametrize("mangle, cause", [
    (lambda h, rows: ["\ufeff" + h] + rows, "byte-order mark"),
    (lambda h, rows: [",".join(f'"{c}"' for c in h.split(","))] + rows, "in quotes"),
    (lambda h, rows: [h.replace(",", ";")] + [r.replace(",", ";").replace(".", ",")
                                             for r in rows], "separated by ';'"),
], ids=["bom", "quoted", "semicolon"])
def test_header_message_shows_the_header_and_the_likely_cause(clean, tmp_path, mangle, cause):
    folder = write_recording(clean[0], tmp_path / "rec")
    lines = (folder / "ft.csv").read_text(encoding="utf-8").splitlines()
    mangled = mangle(lines[0], lines[1:])
    (folder / "ft.csv").write_text("\n".join(mangled) + "\n", encoding="utf-8")
    with pytest.raises(RecordingError, match="column 'time': missing column") as info:
        read_recording(folder)
    message = str(info.value)
    assert f"the header as read is {mangled[0]!r}" in message
    assert "likely cause: " in message and cause in message


def test_a_copied_recording_is_detected(clean, tmp_path):
    import shutil

    folders = write_dataset(clean, tmp_path / "set")
    shutil.copytree(folders[1], tmp_path / "set" / "zz_copy")
    with pytest.raises(RecordingError, match="is a copy of") as info:
        read_dataset(tmp_path / "set")
    assert str(tmp_path / "set" / "zz_copy") in str(info.value)
    assert str(folders[1]) in str(info.value)
    with pytest.warns(UserWarning, match="is a copy of"):
        assert len(read_dataset(tmp_path / "set", on_error="skip")) == 3
    # a different recording that claims the same setup and repetition
    shutil.rmtree(tmp_path / "set" / "zz_copy")
    other = broken(clean[2])
    other.meta["repetition"] = clean[0].repetition
    other.ft["force_z"] = other.ft["force_z"] + 1e-3      # not a byte-for-byte copy
    write_recording(other, tmp_path / "set" / "zz_other")
    with pytest.raises(RecordingError, match="claims setup 'b2c3' repetition 1") as info:
        read_dataset(tmp_path / "set")
    assert info.value.file == "meta.json" and info.value.column == "repetition"


@pytest.mark.parametrize("channel, column, scale, hint", [
    ("ft", "torque_z", 1000.0, "N·mm"),
    ("mocap", "hand_z", 1000.0, "mm instead of m"),
    ("tactile", None, 1000.0, "Pa instead of kPa"),
])
def test_readings_outside_the_physical_range_stop_with_the_recording(clean, channel, column,
                                                                       scale, hint):
    rec = broken(clean[0])
    table = rec.channel(channel)
    columns = [column] if column else list(rec.meta["used_patches"])
    for c in columns:
        table[c] = table[c] * scale
    file = f"{channel}.csv"
    with pytest.raises(RecordingError, match="outside") as info:
        preprocess([clean[1], rec])
    message = str(info.value)
    assert rec.name in message and f"file {file}" in message and hint in message
    assert info.value.column == (column or "grip")
    assert "accept_out_of_range=True" in message
    # the explicit option accepts the data, with a warning (grip x1000 then breaks the
    # contact detection, so that case stops later, at the cycle count)
    with pytest.warns(UserWarning, match="out-of-range"):
        demos = preprocess([clean[1], rec], accept_out_of_range=True, on_error="skip")
    assert len(demos) == (4 if channel == "tactile" else 8)


def test_clean_recordings_lie_inside_the_physical_ranges(clean):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(preprocess(clean)) == 12
