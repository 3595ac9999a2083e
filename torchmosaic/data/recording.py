"""The on-disk format of a demonstration: one folder, four CSV channels and a meta.json.

See ``docs/recording-format.md`` for the full description a real rig has to follow. In short::

    <folder>/
      meta.json    setup, bottle, cap, repetition, used_patches, patch_area, units
      ft.csv       time, torque_z, force_z                (force-torque sensor, ~1 kHz)
      mocap.csv    time, r00..r22, hand_x, hand_y, hand_z (cap rotation, hand position)
      tactile.csv  time, front_<region>..., side_<region>... (2 x 18 patches, kPa)
      truth.csv    time, angle, torque, grip              (optional; synthetic ground truth,
                                                           never read by the pipeline)

Each channel has its own clock (seconds, any offset). Values are written with 17 significant
digits, so :func:`write_recording` followed by :func:`read_recording` is lossless.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchmosaic._io import atomic_open, atomic_write_json
from torchmosaic.progress import progress

__all__ = [
    "DEFAULT_SETUPS",
    "FORMATS",
    "ON_ERROR",
    "RecordingError",
    "Recording",
    "FT_COLUMNS",
    "MOCAP_COLUMNS",
    "TACTILE_REGIONS",
    "TACTILE_COLUMNS",
    "TRUTH_COLUMNS",
    "CHANNELS",
    "write_recording",
    "read_recording",
    "write_dataset",
    "read_dataset",
    "recording_folder_name",
    "PHYSICAL_RANGES",
]

#: The paper's seven setups (Tables 1 and 2).
DEFAULT_SETUPS = ("b1c3", "b2c1", "b2c2", "b2c3", "b2c4", "b3c3", "b4c3")
#: how a folder stores its recordings: this CSV format or ROS bags (:mod:`torchmosaic.data.rosbag`)
FORMATS = ("csv", "rosbag")
#: what reading a folder does with a bad recording: fail listing them all, or skip it
ON_ERROR = ("raise", "skip")

FT_COLUMNS = ("time", "torque_z", "force_z")
MOCAP_COLUMNS = ("time",) + tuple(f"r{i}{j}" for i in range(3) for j in range(3)) + (
    "hand_x", "hand_y", "hand_z")
#: The 18 regions of one Tekscan Grip sensor (distal/middle/proximal phalanges and palm).
TACTILE_REGIONS = (
    "thumb_distal", "thumb_proximal",
    "index_distal", "index_middle", "index_proximal",
    "middle_distal", "middle_middle", "middle_proximal",
    "ring_distal", "ring_middle", "ring_proximal",
    "little_distal", "little_middle", "little_proximal",
    "palm_thenar", "palm_hypothenar", "palm_radial", "palm_ulnar",
)
#: Patch columns of tactile.csv: the front set, then the side set (paper sec. 4.1.2).
TACTILE_COLUMNS = tuple(f"front_{r}" for r in TACTILE_REGIONS) + tuple(
    f"side_{r}" for r in TACTILE_REGIONS)
TRUTH_COLUMNS = ("time", "angle", "torque", "grip")
#: Required columns of each channel file. tactile.csv needs ``time`` and the used patches.
CHANNELS = {"ft": FT_COLUMNS, "mocap": MOCAP_COLUMNS, "tactile": ("time",)}
#: (channel file, column) -> (low, high, unit, what the range is): readings outside cannot
#: come from the rig, so they stop preprocessing unless ``accept_out_of_range=True``. The F/T
#: ranges are those of an ATI Mini45 SI-145-5 (a sensor cannot read beyond its range); the
#: grip range is what a hand can squeeze (the strongest power grips reach about 500 N).
PHYSICAL_RANGES = {
    ("ft.csv", "torque_z"): (-5.0, 5.0, "N·m", "the F/T sensor's torque range"),
    ("ft.csv", "force_z"): (-290.0, 290.0, "N", "the F/T sensor's force range"),
    ("mocap.csv", "hand_x"): (-5.0, 5.0, "m", "a motion-capture volume"),
    ("mocap.csv", "hand_y"): (-5.0, 5.0, "m", "a motion-capture volume"),
    ("mocap.csv", "hand_z"): (-5.0, 5.0, "m", "a motion-capture volume"),
    ("tactile.csv", "grip"): (-50.0, 500.0, "N", "a hand's plausible grip force"),
}
#: The usual cause of a reading out of its range, per unit.
UNIT_HINTS = {
    "N·m": "torque written in N·mm instead of N·m (x1000)?",
    "N": "force written in another unit (mN, or grams-force)?",
    "m": "positions written in mm instead of m (x1000)?",
}
_GRIP_HINT = ("patch pressures in Pa instead of kPa, or patch_area in cm^2 or mm^2 instead "
              "of m^2 (meta.json)?")

_META_REQUIRED = {"setup": str, "bottle": str, "cap": str, "repetition": int,
                  "used_patches": list, "patch_area": (dict, float, int)}


class RecordingError(ValueError):
    """A recording (or several) cannot be used; the message names folder, file and column.

    Attributes
    ----------
    folder, file, column : str or None
        Where the problem is (for a single problem).
    errors : list of RecordingError
        The individual problems when several recordings are bad (else ``[self]``).
    """

    def __init__(self, message: str, *, folder=None, file=None, column=None, errors=None,
                 fix=None):
        self.fix = fix
        self.folder = None if folder is None else str(folder)
        self.file = file
        self.column = column
        self.errors = list(errors) if errors else [self]
        self.detail = message
        where = []
        if folder is not None:
            where.append(f"folder {self.folder}")
        if file is not None:
            where.append(f"file {file}")
        if column is not None:
            where.append(f"column {column!r}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)

    @classmethod
    def collect(cls, errors: list[RecordingError], what: str) -> RecordingError:
        """One error that lists every bad recording (keeping folder/file/column if only one)."""
        hint = "Fix or remove them, or pass on_error='skip' to leave them out with a warning."
        fixes = {e.fix for e in errors if e.fix}
        fix = (fixes.pop() if len(fixes) == 1 else
               "fix or remove them, or on_error='skip' to leave them out with a warning")
        if len(errors) == 1:
            e = errors[0]
            return cls(f"{e.detail}\n(1 bad recording while {what}. {hint})", folder=e.folder,
                       file=e.file, column=e.column, errors=errors, fix=fix)
        lines = "\n".join(f"  - {e}" for e in errors)
        return cls(f"{len(errors)} bad recording(s) while {what}:\n{lines}\n{hint}",
                   errors=errors, fix=fix)


@dataclass(eq=False)
class Recording:
    """One demonstration: its metadata and the raw channels, each a dict column -> array.

    Parameters
    ----------
    meta : dict
        The contents of meta.json (see ``docs/recording-format.md``).
    ft, mocap, tactile : dict of str -> ndarray, shape (N_channel,)
        Columns of each channel file, ``"time"`` first, each on its own clock.
    truth : dict of str -> ndarray, shape (N,), optional
        Ground truth at 100 Hz (``time`` relative to the last tap, ``angle``, ``torque``,
        ``grip``) for synthetic recordings. The pipeline never reads it.
    source : str, optional
        The folder it was read from (used in error messages).
    """

    meta: dict
    ft: dict
    mocap: dict
    tactile: dict
    truth: dict | None = None
    source: str | None = field(default=None, compare=False)

    @property
    def setup(self) -> str:
        return self.meta["setup"]

    @property
    def bottle(self) -> str:
        return self.meta["bottle"]

    @property
    def cap(self) -> str:
        return self.meta["cap"]

    @property
    def repetition(self) -> int:
        return int(self.meta["repetition"])

    @property
    def name(self) -> str:
        """A readable identifier: the source folder, else ``<setup>_r<repetition>``."""
        if self.source:
            return self.source
        try:
            return recording_folder_name(self)
        except (KeyError, TypeError, ValueError):
            return "<recording>"

    def channel(self, name: str) -> dict:
        """The columns of channel ``"ft"``, ``"mocap"``, ``"tactile"`` or ``"truth"``."""
        table = getattr(self, name)
        if table is None:
            raise RecordingError(f"no {name} data", folder=self.name, file=f"{name}.csv")
        return table

    def __eq__(self, other) -> bool:
        return isinstance(other, Recording) and self.equals(other)

    __hash__ = None  # mutable

    def equals(self, other: Recording) -> bool:
        """Exact equality of metadata and every column (bit for bit); ``source`` is ignored."""
        if self.meta != other.meta:
            return False
        for name in ("ft", "mocap", "tactile", "truth"):
            a, b = getattr(self, name), getattr(other, name)
            if (a is None) != (b is None):
                return False
            if a is None:
                continue
            if list(a) != list(b):
                return False
            if not all(np.array_equal(np.asarray(a[k]), np.asarray(b[k]), equal_nan=True)
                       for k in a):
                return False
        return True


def recording_folder_name(rec: Recording) -> str:
    """Default folder name of a recording inside a data set: ``<setup>_r<repetition>``."""
    return f"{rec.meta['setup']}_r{int(rec.meta['repetition'])}"


# ---- writing ---------------------------------------------------------------------------

def _write_csv(path: Path, table: dict) -> None:
    columns = list(table)
    data = np.column_stack([np.asarray(table[c], dtype=np.float64) for c in columns])
    buffer = io.StringIO()
    buffer.write(",".join(columns) + "\n")
    np.savetxt(buffer, data, delimiter=",", fmt="%.17g")
    with atomic_open(path, "w", encoding="utf-8", newline="") as handle:
        handle.write(buffer.getvalue())


def write_recording(rec: Recording, folder) -> Path:
    """Write one recording to ``folder`` (created if needed), every file atomically.

    Parameters
    ----------
    rec : Recording
    folder : path-like

    Returns
    -------
    Path
        The folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("ft", "mocap", "tactile", "truth"):
        table = getattr(rec, name)
        if table is not None:
            _write_csv(folder / f"{name}.csv", table)
    atomic_write_json(folder / "meta.json", rec.meta)  # last: a folder with meta.json is complete
    return folder


def write_dataset(recordings, folder, *, progress: bool = False,
                  write_one=write_recording) -> list[Path]:
    """Write recordings to ``folder/<setup>_r<repetition>/`` (one folder each).

    Parameters
    ----------
    write_one : callable (Recording, folder) -> Path
        How one recording is written (:func:`write_recording`: CSV files).

    Returns
    -------
    list of Path
        The recording folders, in input order.
    """
    folder = Path(folder)
    names = [recording_folder_name(r) for r in recordings]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"write_dataset: several recordings would go to the same folder "
                         f"{duplicates}; give each (setup, repetition) once")
    return [write_one(rec, folder / name)
            for rec, name in _bar(zip(recordings, names), progress, len(names), "write")]


# ---- reading ---------------------------------------------------------------------------

def _decode(folder: Path, file: str, raw: bytes) -> str:
    """UTF-8 text of a channel file; a RecordingError naming the line for any other encoding."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as error:
        line = raw.count(b"\n", 0, error.start) + 1
        column = error.start - (raw.rfind(b"\n", 0, error.start) + 1) + 1
        byte = raw[error.start:error.start + 1]
        guess = byte.decode("latin-1")
        raise RecordingError(
            f"line {line}, character {column}: byte 0x{byte.hex()} is not UTF-8; the file "
            f"was written in another encoding (in latin-1 / Windows-1252 it would be "
            f"{guess!r}, e.g. 'temp_°C'). Save it as UTF-8, or write the column names in "
            "plain ASCII", folder=folder, file=file,
            fix=f"re-save {file} as UTF-8 (or on_error='skip' to leave this recording out)"
        ) from None


def _header_cause(header: str, columns: list[str]) -> str | None:
    """The likely reason a header does not name the required columns, if one is visible."""
    if header.startswith("\ufeff"):
        return ("the file starts with a UTF-8 byte-order mark (BOM, added by e.g. Excel's "
                "'CSV UTF-8'); save it without the BOM")
    if any(len(c) >= 2 and c[0] == c[-1] and c[0] in "\"'" for c in columns):
        return "the column names are in quotes; write them without quotes"
    if ";" in header and len(columns) == 1:
        return ("the columns are separated by ';' (a spreadsheet's export in a locale with "
                "comma decimals); write ',' between columns and '.' as the decimal point")
    if "\t" in header and len(columns) == 1:
        return "the columns are separated by tabs; write ',' between columns"
    return None


def _read_csv(folder: Path, file: str, required: tuple) -> dict:
    path = folder / file
    if not path.is_file():
        raise RecordingError(
            "missing channel file; every recording needs meta.json, ft.csv, mocap.csv and "
            "tactile.csv (see docs/recording-format.md)", folder=folder, file=file)
    content = _decode(folder, file, path.read_bytes())
    header, _, text = content.partition("\n")
    header = header.strip("\r\n ")
    columns = [c.strip() for c in header.split(",")] if header else []
    if not columns or any(not c for c in columns):
        raise RecordingError(f"bad or empty header line {header!r}; the first line must name the "
                             "columns, separated by commas", folder=folder, file=file)
    duplicates = sorted({c for c in columns if columns.count(c) > 1})
    if duplicates:
        raise RecordingError(f"duplicate column(s) {duplicates}", folder=folder, file=file)
    for column in required:
        if column not in columns:
            cause = _header_cause(header, columns)
            raise RecordingError(
                f"missing column; required columns are {list(required)}; the header as read "
                f"is {header!r}" + (f"; likely cause: {cause}" if cause else ""),
                folder=folder, file=file, column=column,
                fix=cause.rpartition("; ")[2] if cause else None)
    rows = [line for line in text.splitlines() if line.strip()]
    if not rows:
        raise RecordingError("no data rows", folder=folder, file=file, column=columns[0])
    try:
        data = np.loadtxt(io.StringIO("\n".join(rows)), delimiter=",", ndmin=2)
        if data.shape[1] == len(columns):
            return {c: data[:, j].copy() for j, c in enumerate(columns)}
    except ValueError:
        pass
    data = np.empty((len(rows), len(columns)))  # slow path: find the bad line for the message
    for i, line in enumerate(rows):
        fields = line.split(",")
        if len(fields) != len(columns):
            raise RecordingError(f"line {i + 2} has {len(fields)} fields, the header has "
                                 f"{len(columns)}", folder=folder, file=file)
        try:
            data[i] = [float(x) for x in fields]
        except ValueError:
            bad = next(j for j, x in enumerate(fields) if not _is_float(x))
            raise RecordingError(f"line {i + 2}: {fields[bad]!r} is not a number",
                                 folder=folder, file=file, column=columns[bad]) from None
    return {c: data[:, j].copy() for j, c in enumerate(columns)}


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_meta(folder: Path) -> dict:
    path = folder / "meta.json"
    if not path.is_file():
        raise RecordingError("missing meta.json (setup, bottle, cap, repetition, used_patches, "
                             "patch_area, units)", folder=folder, file="meta.json")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"malformed JSON ({exc})", folder=folder, file="meta.json") from None
    check_meta(meta, folder=folder)
    return meta


def check_meta(meta, *, folder=None) -> None:
    """Validate the fields of a meta.json mapping; raise :class:`RecordingError` naming one."""
    if not isinstance(meta, dict):
        raise RecordingError(f"must hold a JSON object, got {type(meta).__name__}",
                             folder=folder, file="meta.json")
    for key, kind in _META_REQUIRED.items():
        if key not in meta:
            raise RecordingError(f"missing field {key!r}; required fields are "
                                 f"{sorted(_META_REQUIRED)}", folder=folder, file="meta.json",
                                 column=key)
        value = meta[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            kinds = kind if isinstance(kind, tuple) else (kind,)
            raise RecordingError(
                f"field {key!r} must be {' or '.join(k.__name__ for k in kinds)}, got {value!r}",
                folder=folder, file="meta.json", column=key)
    if meta["repetition"] < 1:
        raise RecordingError(f"field 'repetition' must be >= 1, got {meta['repetition']}",
                             folder=folder, file="meta.json", column="repetition")
    if meta["setup"] != f"{meta['bottle']}{meta['cap']}":
        raise RecordingError(f"field 'setup' {meta['setup']!r} must be bottle + cap "
                             f"({meta['bottle']!r} + {meta['cap']!r})", folder=folder,
                             file="meta.json", column="setup")
    used = meta["used_patches"]
    if not used or not all(isinstance(p, str) for p in used):
        raise RecordingError("field 'used_patches' must be a non-empty list of tactile.csv "
                             "column names", folder=folder, file="meta.json",
                             column="used_patches")
    area = meta["patch_area"]
    areas = area.values() if isinstance(area, dict) else [area]
    if isinstance(area, dict):
        missing = [p for p in used if p not in area]
        if missing:
            raise RecordingError(f"field 'patch_area' lacks the used patch(es) {missing}",
                                 folder=folder, file="meta.json", column="patch_area")
    for a in areas:
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a) \
                or a <= 0:
            raise RecordingError(f"field 'patch_area' must hold positive areas in m^2, got {a!r}",
                                 folder=folder, file="meta.json", column="patch_area")


def read_recording(folder) -> Recording:
    """Read one recording folder written by :func:`write_recording` or by a real rig.

    Raises
    ------
    RecordingError
        Naming the folder, file and column of the first problem found (missing file or
        column, unparsable value, malformed meta.json).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError("not a folder", folder=folder)
    meta = _read_meta(folder)
    ft = _read_csv(folder, "ft.csv", FT_COLUMNS)
    mocap = _read_csv(folder, "mocap.csv", MOCAP_COLUMNS)
    tactile = _read_csv(folder, "tactile.csv", ("time",) + tuple(meta["used_patches"]))
    truth = None
    if (folder / "truth.csv").is_file():
        truth = _read_csv(folder, "truth.csv", TRUTH_COLUMNS)
    return Recording(meta=meta, ft=ft, mocap=mocap, tactile=tactile, truth=truth,
                     source=str(folder))


def read_dataset(folder, *, on_error: str = "raise", progress: bool = False) -> list[Recording]:
    """Read every recording folder (each subfolder) of a data set, in sorted order.

    Parameters
    ----------
    folder : path-like
    on_error : {"raise", "skip"}
        ``"raise"`` fails with one :class:`RecordingError` that lists *all* bad recordings;
        ``"skip"`` leaves them out with a warning that names each one.
    """
    return read_folders(folder, read_recording, on_error=on_error, progress=progress)


def read_folders(folder, read_one, *, on_error: str = "raise",
                 progress: bool = False) -> list[Recording]:
    """``read_one(subfolder)`` for every subfolder of ``folder`` (sorted), then one error for
    every bad recording and copy (or a warning each, ``on_error="skip"``).

    A problem that names no folder gets the subfolder's name.
    """
    _check_on_error(on_error)
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError("data set folder does not exist", folder=folder)
    subfolders = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not subfolders:
        raise RecordingError("no recording folders inside (one subfolder per demonstration)",
                             folder=folder)
    recordings, errors = [], []
    for sub in _bar(subfolders, progress, len(subfolders), "read"):
        try:
            recordings.append(read_one(sub))
        except RecordingError as exc:
            if exc.folder is None:
                exc = RecordingError(exc.detail, folder=sub, file=exc.file, column=exc.column,
                                     fix=exc.fix)
            errors.append(exc)
    recordings, duplicates = _drop_duplicates(recordings)
    return handle_errors(recordings, errors + duplicates, on_error, "reading " + str(folder))


def _content_digest(rec: Recording) -> str:
    """The channel files' bytes (a CSV folder), else the channels' values (a bag's)."""
    digest = hashlib.sha256()
    folder = Path(rec.source)
    files = [folder / name for name in ("ft.csv", "mocap.csv", "tactile.csv")]
    if all(f.is_file() for f in files):
        for path in files:
            digest.update(path.read_bytes())
        return digest.hexdigest()
    for name in ("ft", "mocap", "tactile"):
        for column, values in getattr(rec, name).items():
            digest.update(f"{name}.{column}".encode())
            digest.update(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return digest.hexdigest()


def _drop_duplicates(recordings: list[Recording]) -> tuple[list[Recording], list]:
    """Keep the first of recordings that are copies, or that claim the same setup and
    repetition; a RecordingError for each later one."""
    kept, errors = [], []
    by_digest, by_key = {}, {}
    for rec in recordings:
        digest = _content_digest(rec) if rec.source else None
        key = (rec.setup, rec.repetition)
        if digest is not None and digest in by_digest:
            errors.append(RecordingError(
                f"is a copy of {by_digest[digest]} (the same ft, mocap and tactile "
                "channels); it would be used twice. Remove the copy",
                folder=rec.source, fix=f"remove the folder {rec.source}"))
            continue
        if key in by_key:
            errors.append(RecordingError(
                f"claims setup {key[0]!r} repetition {key[1]}, as {by_key[key]} does; each "
                "(setup, repetition) may appear once (held-out splits go by repetition). "
                "Fix 'repetition' or remove one of them", folder=rec.source, file="meta.json",
                column="repetition", fix=f"fix 'repetition' in {rec.source}/meta.json"))
            continue
        if digest is not None:
            by_digest[digest] = rec.source
        by_key[key] = rec.source
        kept.append(rec)
    return kept, errors


def handle_errors(good: list, errors: list, on_error: str, what: str) -> list:
    """Raise all ``errors`` at once, or warn about each, per ``on_error``."""
    if errors:
        if on_error == "raise":
            raise RecordingError.collect(errors, what)
        for exc in errors:
            warnings.warn(f"skipping bad recording: {exc}", stacklevel=3)
    return good


def _check_on_error(on_error: str) -> None:
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")


def _bar(iterable, enabled, total, desc):
    return progress(iterable, enabled=enabled, desc=desc, total=total, unit="demo")
