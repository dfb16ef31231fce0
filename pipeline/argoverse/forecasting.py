"""Argoverse v1 forecasting CSVs (docs/format.md#argoverse-v1-input-files): parse, write, read.

Parsing is columnar: many files are concatenated (header lines dropped) and parsed by one
pyarrow call, then every check and the (track, step) ordering run as whole-batch numpy
operations keyed by file index. A file that breaks the batch parse is re-parsed alone so the
error names it. A split is read from `<root>/<split dir>/*.csv` or streamed from the official
tarball without extracting it.

Beyond the layout, a file is rejected (one `DataError` naming it, and the line where there is
one) when a number is missing or not finite, an X/Y lies outside |X|, |Y| <= `MAX_ABS_COORD`,
its distinct timestamps are not `PERIOD` +/- `PERIOD_TOLERANCE` apart, or another file of the
split has the same sequence id (`1.csv` and `001.csv`). A UTF-8 BOM before the header is skipped.
"""

from __future__ import annotations

import gzip
import tarfile
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from ssl_lanes.errors import DataError

from ..constants import (
    CSV_COLUMNS,
    MAX_ABS_COORD,
    SAMPLING_HZ,
    SPLIT_DIRS,
    SPLIT_STEPS,
    SPLIT_TARBALLS,
)
from ..types import City, ForecastingSequence, ObjectType, Split
from .map_files import atomic_write

HEADER = ",".join(CSV_COLUMNS)
_HEADER_BYTES = HEADER.encode()
_BOM = b"\xef\xbb\xbf"  # UTF-8 byte order mark, written before the header by some Windows tools
_TYPE_CODES = {t.name: int(t) for t in ObjectType}
_CITY_CODES = {c.value: i for i, c in enumerate(City)}
_CITIES = list(City)
_PARSE = pacsv.ParseOptions(ignore_empty_lines=False)
# Strings are dictionary-encoded after reading: ~40% cheaper than dictionary columns in the reader.
_CONVERT = pacsv.ConvertOptions(
    column_types={"TIMESTAMP": pa.float64(), "TRACK_ID": pa.string(), "OBJECT_TYPE": pa.string(),
                  "X": pa.float64(), "Y": pa.float64(), "CITY_NAME": pa.string()},
)
_MAX_STEPS = np.iinfo(np.int16).max
#: Sampling period of a forecasting CSV and the tolerance on each gap between consecutive distinct
#: timestamps. Released timestamps are LiDAR sweep times in float seconds (e.g. 315969904.5...),
#: 0.1 s apart up to a few milliseconds of jitter; +/- 0.02 s (20 %) accepts any such jitter with
#: a wide margin while rejecting a dropped sweep (0.2 s), a stall (1.1 s), 1 Hz or 20 Hz data.
#: The synthetic generator writes exact 0.1 s steps rounded to 1 us, well inside.
PERIOD = 1.0 / SAMPLING_HZ
PERIOD_TOLERANCE = 0.02
DEFAULT_BATCH = 64


@dataclass(frozen=True)
class SequenceRef:
    """One sequence of a split: its id and where it is (a file, or `tarball:member`)."""

    seq_id: int
    source: str


def _stem_id(source: str) -> int | None:
    name = source.replace("\\", "/").rsplit("/", 1)[-1]
    stem = name[:-4] if name.endswith(".csv") else name
    return int(stem) if stem.isascii() and stem.isdigit() else None


def _short(text: object, limit: int = 300) -> str:
    """`str(text)` cut to `limit` characters (pyarrow quotes whole rows in its messages)."""
    text = str(text)
    return text if len(text) <= limit else text[:limit] + "..."


def _split_name(split: Split | str) -> str:
    return Split(split).value


# ---------------------------------------------------------------------------------------------
# Parsing


def _header_problem(first_line: bytes) -> str:
    got = first_line[:200].decode("utf-8", "replace")
    if "\r" in got:
        return "lines end in a bare CR; expected LF or CRLF line ends"
    cols = got.split(",")
    missing = [c for c in CSV_COLUMNS if c not in cols]
    extra = [c for c in cols if c not in CSV_COLUMNS]
    detail = "; ".join(([f"missing {', '.join(missing)}"] if missing else [])
                       + ([f"unexpected {', '.join(map(repr, extra))}"] if extra else []))
    return f"header is {got!r}, expected {HEADER!r}" + (f" ({detail})" if detail else "")


def _split_body(data: bytes) -> tuple[bytes, int] | str:
    """(data rows ending in one newline, number of rows), or the problem with the file."""
    if data.startswith(_BOM):
        data = data[len(_BOM):]
    if not data.strip():
        return "empty file"
    head, _, body = data.partition(b"\n")
    if head.rstrip(b"\r") != _HEADER_BYTES:
        return _header_problem(head.rstrip(b"\r"))
    body = body.rstrip(b"\r\n")
    if not body:
        return "no data rows after the header"
    return body + b"\n", body.count(b"\n") + 1


def _read_table(body: bytes) -> pa.Table:
    opts = pacsv.ReadOptions(column_names=list(CSV_COLUMNS), use_threads=False,
                             block_size=max(len(body) + 1, 1 << 20))
    return pacsv.read_csv(pa.py_buffer(body), read_options=opts, parse_options=_PARSE,
                          convert_options=_CONVERT)


def _dict_column(table: pa.Table, name: str) -> tuple[np.ndarray, list[str]]:
    """(per-row codes into the dictionary, dictionary values) of a string column."""
    col = pc.dictionary_encode(table.column(name).combine_chunks())
    return col.indices.to_numpy(zero_copy_only=False), col.dictionary.to_pylist()


def _total_order(ts: np.ndarray) -> np.ndarray:
    """int64 keys ordered like the finite float64 values (-0.0 and 0.0 are adjacent keys)."""
    bits = np.ascontiguousarray(ts, dtype=np.float64).view(np.int64)
    return bits ^ ((bits >> 63) & np.int64(0x7FFFFFFFFFFFFFFF))


def _first_per_file(rows: np.ndarray, file: np.ndarray) -> np.ndarray:
    """The first of `rows` (ascending indices into `file`) of each file present."""
    if not rows.size:
        return rows
    f = file[rows]
    return rows[np.r_[True, f[1:] != f[:-1]]]


class _Batch:
    """One parsed batch of files: whole-batch arrays plus per-file problems."""

    def __init__(self, table: pa.Table, counts: np.ndarray, sources: Sequence[str],
                 expected_steps: int | None) -> None:
        self.sources = sources
        self.problems: dict[int, str] = {}
        n = len(counts)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        self.offsets = offsets
        file = np.repeat(np.arange(n, dtype=np.int64), counts)
        ts = table.column("TIMESTAMP").to_numpy()
        x, y = table.column("X").to_numpy(), table.column("Y").to_numpy()
        ts = self._check_numbers(file, ts, x, y)
        xy = np.stack([x, y], axis=1)
        types, type_names = _dict_column(table, "OBJECT_TYPE")
        row_type = np.array([_TYPE_CODES.get(t, -1) for t in type_names], dtype=np.int64)[types]
        self._check_codes(file, row_type, type_names, types, "OBJECT_TYPE",
                          ", ".join(_TYPE_CODES))
        cities, city_names = _dict_column(table, "CITY_NAME")
        row_city = np.array([_CITY_CODES.get(c, -1) for c in city_names], dtype=np.int64)[cities]
        self._check_codes(file, row_city, city_names, cities, "CITY_NAME",
                          ", ".join(_CITY_CODES))
        self.file_city = self._check_city(row_city)
        track_codes, track_names = _dict_column(table, "TRACK_ID")
        self.track_names = track_names
        self._steps(file, ts)
        self._tracks(file, row_type, track_codes, track_names, ts, xy)
        self._check_agent_and_steps(expected_steps)

    # -- checks that attribute a problem to each file (first problem wins) -------------------

    def _flag(self, f: int, problem: str) -> None:
        self.problems.setdefault(int(f), problem)

    def _line(self, row: int, f: int) -> int:
        return int(row - self.offsets[f]) + 2  # 1-based, after the header

    def _check_numbers(self, file: np.ndarray, ts: np.ndarray, x: np.ndarray, y: np.ndarray
                       ) -> np.ndarray:
        """Flag rows with a null/NaN/inf number or an X/Y beyond `MAX_ABS_COORD`; return `ts`
        with non-finite values set to 0 for sorting.

        Coordinates become float32 downstream; |X|, |Y| <= 1e6 m keeps every accepted value
        finite (and accurate to ~0.06 m) after that conversion.
        """
        ts_ok = np.isfinite(ts)
        ok = ts_ok & (np.abs(x) <= MAX_ABS_COORD) & (np.abs(y) <= MAX_ABS_COORD)  # False on NaN
        if ok.all():
            return ts
        for r in _first_per_file(np.flatnonzero(~ok), file):
            vals = {"TIMESTAMP": ts[r], "X": x[r], "Y": y[r]}
            where = f"line {self._line(r, file[r])}"
            cols = [k for k, v in vals.items() if not np.isfinite(v)]
            if cols:
                self._flag(file[r], f"{where}: {', '.join(cols)} missing or not finite (NaN/inf)")
            else:
                col = "X" if abs(vals["X"]) > MAX_ABS_COORD else "Y"
                self._flag(file[r], f"{where}: {col} {float(vals[col])!r} is outside the plausible "
                                    f"city extent (|X|, |Y| <= {MAX_ABS_COORD:.0f} m)")
        return ts if ts_ok.all() else np.where(ts_ok, ts, 0.0)

    def _check_codes(self, file: np.ndarray, codes: np.ndarray, names: list[str],
                     raw: np.ndarray, column: str, allowed: str) -> None:
        for r in _first_per_file(np.flatnonzero(codes < 0), file):
            self._flag(file[r], f"line {self._line(r, file[r])}: unknown {column} "
                                f"{names[raw[r]]!r} (expected {allowed})")

    def _check_city(self, row_city: np.ndarray) -> np.ndarray:
        starts = self.offsets[:-1]
        lo = np.minimum.reduceat(row_city, starts)
        hi = np.maximum.reduceat(row_city, starts)
        for f in np.flatnonzero((lo != hi) & (lo >= 0)):
            names = sorted({_CITIES[c].value for c in row_city[starts[f]:self.offsets[f + 1]]})
            self._flag(f, f"mixed CITY_NAME values {', '.join(names)}")
        return lo

    def _steps(self, file: np.ndarray, ts: np.ndarray) -> None:
        """Step of each row = rank of its timestamp among the file's unique timestamps."""
        order = np.lexsort((_total_order(ts), file))
        ts_s = ts[order]
        new = np.ones(len(ts), dtype=bool)
        new[1:] = (ts_s[1:] != ts_s[:-1]) | (file[order][1:] != file[order][:-1])
        uniq = np.cumsum(new) - 1
        self.ts_start = uniq[self.offsets[:-1]]  # first unique index of each file
        self.num_steps = uniq[self.offsets[1:] - 1] - self.ts_start + 1
        step = np.empty(len(ts), dtype=np.int64)
        step[order] = uniq - self.ts_start[file[order]]
        self.unique_ts = ts_s[new]
        self.step = step
        for f in np.flatnonzero(self.num_steps > _MAX_STEPS):
            self._flag(f, f"{self.num_steps[f]} timestamps, more than {_MAX_STEPS}")
        self._check_period()

    def _check_period(self) -> None:
        """Flag files whose consecutive distinct timestamps are not `PERIOD` +/- tolerance apart."""
        u, starts = self.unique_ts, self.ts_start
        with np.errstate(over="ignore"):  # -1e308 to 1e308 is an inf gap, flagged below
            gap = u[1:] - u[:-1]
        bad = (gap < PERIOD - PERIOD_TOLERANCE) | (gap > PERIOD + PERIOD_TOLERANCE)
        bad[starts[1:] - 1] = False  # pairs across two files
        if not bad.any():
            return
        pairs = np.flatnonzero(bad)
        files = np.searchsorted(starts, pairs, side="right") - 1
        first = np.r_[True, files[1:] != files[:-1]]
        for j, f in zip(pairs[first].tolist(), files[first].tolist(), strict=True):
            step = j - int(starts[f])
            self._flag(f, f"TIMESTAMP gap of {gap[j]:.4g} s between steps {step} and {step + 1} "
                          f"({float(u[j])!r} to {float(u[j + 1])!r}); expected {PERIOD:g} s "
                          f"+/- {PERIOD_TOLERANCE:g} s ({SAMPLING_HZ} Hz)")

    def _tracks(self, file: np.ndarray, row_type: np.ndarray, codes: np.ndarray,
                names: list[str], ts: np.ndarray, xy: np.ndarray) -> None:
        """Order rows by (file, AGENT first, TRACK_ID, step) and number the tracks per file."""
        rank = np.empty(len(names), dtype=np.int64)
        rank[sorted(range(len(names)), key=names.__getitem__)] = np.arange(len(names))
        if "" in names:
            rows = np.flatnonzero(codes == names.index(""))
            for r in _first_per_file(rows, file):
                self._flag(file[r], f"line {self._line(r, file[r])}: empty TRACK_ID")
        non_agent = (row_type != ObjectType.AGENT).astype(np.int64)
        track_key = (file << 25) | (non_agent << 24) | rank[codes]
        order = np.argsort((track_key << 16) | np.minimum(self.step, _MAX_STEPS))
        key_s, step_s, file_s = track_key[order], self.step[order], file[order]
        type_s = row_type[order]
        new = np.ones(len(order), dtype=bool)
        new[1:] = key_s[1:] != key_s[:-1]
        track = np.cumsum(new) - 1
        first_rows = np.flatnonzero(new)
        self.track_start = np.append(track[self.offsets[:-1]], len(first_rows))
        self.track_type = type_s[first_rows]
        self.track_code = codes[order[first_rows]]
        self.track_file = file_s[first_rows]
        self.track_rows = np.diff(np.append(first_rows, len(order)))
        dup = np.flatnonzero(~new[1:] & (step_s[1:] == step_s[:-1])) + 1
        for i in _first_per_file(dup, file_s):
            f = file_s[i]
            self._flag(f, f"duplicate rows for TRACK_ID {names[codes[order[i]]]!r} at "
                          f"TIMESTAMP {float(ts[order[i]])!r} (lines {self._line(order[i - 1], f)} "
                          f"and {self._line(order[i], f)})")
        # A TRACK_ID is one track, of one OBJECT_TYPE: AV/OTHERS mixes stay in one group,
        # an AGENT/other mix makes a second group with the AGENT's TRACK_ID.
        mixed_rows = np.flatnonzero(type_s != self.track_type[track])
        agent_code = np.full(len(self.offsets) - 1, -1, dtype=np.int64)
        is_agent = self.track_type == ObjectType.AGENT
        agent_code[self.track_file[is_agent]] = self.track_code[is_agent]
        mixed_tracks = np.flatnonzero(~is_agent & (self.track_code
                                                   == agent_code[self.track_file]))
        mixed = [*zip(file_s[mixed_rows], codes[order[mixed_rows]], strict=True),
                 *zip(self.track_file[mixed_tracks], self.track_code[mixed_tracks], strict=True)]
        for f, c in mixed:
            self._flag(f, f"TRACK_ID {names[c]!r} has more than one OBJECT_TYPE")
        self.row_track = (track - self.track_start[file_s]).astype(np.int32)
        self.row_step = step_s.astype(np.int16)
        self.xy = xy[order]

    def _check_agent_and_steps(self, expected_steps: int | None) -> None:
        n = len(self.offsets) - 1
        is_agent = self.track_type == ObjectType.AGENT
        agents = np.bincount(self.track_file[is_agent], minlength=n)
        for f in np.flatnonzero(agents != 1):
            self._flag(f, "no AGENT track" if agents[f] == 0
                       else f"{agents[f]} AGENT tracks, expected exactly one")
        if expected_steps is not None:
            for f in np.flatnonzero(self.num_steps != expected_steps):
                self._flag(f, f"{self.num_steps[f]} timestamps, expected {expected_steps}")
        agent_rows = np.zeros(n, dtype=np.int64)
        agent_rows[self.track_file[is_agent]] = self.track_rows[is_agent]
        for f in np.flatnonzero((agents == 1) & (agent_rows != self.num_steps)):
            self._flag(f, f"AGENT observed at {agent_rows[f]} of {self.num_steps[f]} timestamps")

    # -- results -----------------------------------------------------------------------------

    def sequence(self, f: int, seq_id: int) -> ForecastingSequence:
        lo, hi = self.offsets[f], self.offsets[f + 1]
        t0, t1 = self.track_start[f], self.track_start[f + 1]
        s0 = self.ts_start[f]
        names = self.track_names
        return ForecastingSequence(
            seq_id=seq_id,
            city=_CITIES[int(self.file_city[f])],
            source=self.sources[f],
            timestamps=self.unique_ts[s0:s0 + self.num_steps[f]].copy(),
            track_ids=tuple(names[c] for c in self.track_code[t0:t1].tolist()),
            object_types=self.track_type[t0:t1].astype(np.int8),
            row_track=self.row_track[lo:hi].copy(),
            row_step=self.row_step[lo:hi].copy(),
            xy=self.xy[lo:hi].copy(),
        )


def parse_forecasting_batch(files: Sequence[tuple[str, bytes]], expected_steps: int | None = None
                            ) -> list[ForecastingSequence | DataError]:
    """Parse many CSVs with one pyarrow call; per file, its sequence or its `DataError`.

    `files` holds (source, bytes) pairs; the sequence id is the integer stem of the source.
    """
    results: list[ForecastingSequence | DataError | None] = [None] * len(files)
    ids: list[int] = []
    bodies: list[bytes] = []
    counts: list[int] = []
    good: list[int] = []
    for i, (source, data) in enumerate(files):
        seq_id = _stem_id(source)
        split = _split_body(data) if seq_id is not None else "file stem is not an integer id"
        if isinstance(split, str):
            results[i] = DataError(source, split)
            continue
        good.append(i)
        ids.append(seq_id)
        bodies.append(split[0])
        counts.append(split[1])
    if good:
        sources = [files[i][0] for i in good]
        parsed = _parse_bodies(bodies, counts, sources, ids, expected_steps)
        for i, seq in zip(good, parsed, strict=True):
            results[i] = seq
    return results  # type: ignore[return-value]


def _parse_bodies(bodies: list[bytes], counts: list[int], sources: list[str], ids: list[int],
                  expected_steps: int | None) -> list[ForecastingSequence | DataError]:
    single = len(bodies) == 1
    table = None
    try:
        table = _read_table(b"".join(bodies))
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
        if single:
            return [DataError(sources[0], f"cannot parse CSV: {_short(e)}")]
    if single:
        counts = [table.num_rows]  # bare-CR line ends make more rows than newlines
    elif table is None or table.num_rows != sum(counts):
        # A file broke the batch (bad value, odd line endings): parse each file alone.
        return [_parse_bodies([b], [c], [s], [i], expected_steps)[0]
                for b, c, s, i in zip(bodies, counts, sources, ids, strict=True)]
    batch = _Batch(table, np.asarray(counts, dtype=np.int64), sources, expected_steps)
    return [DataError(sources[f], batch.problems[f]) if f in batch.problems
            else batch.sequence(f, ids[f]) for f in range(len(bodies))]


def parse_forecasting_csv(data: bytes, source: str, expected_steps: int | None = None
                          ) -> ForecastingSequence:
    """Parse one forecasting CSV (raises `DataError` naming `source`).

    `expected_steps` (50 for train/val, 20 for test) is the exact number of timestamps required.
    """
    result = parse_forecasting_batch([(source, data)], expected_steps)[0]
    if isinstance(result, DataError):
        raise result
    return result


# ---------------------------------------------------------------------------------------------
# Writing


def forecasting_csv_bytes(seq: ForecastingSequence) -> bytes:
    """The CSV text of `seq`: rows by timestamp, then track order; floats as `repr`.

    `repr` is the shortest text that reads back to the same float, so values read from a
    released file are written back exactly as released (e.g. `2570.1289062`).
    """
    order = np.lexsort((seq.row_track, seq.row_step))
    ts = seq.timestamps[seq.row_step[order]].tolist()
    tracks = seq.row_track[order].tolist()
    xs, ys = seq.xy[order, 0].tolist(), seq.xy[order, 1].tolist()
    prefix = [f"{tid},{ObjectType(int(t)).name}," for tid, t in
              zip(seq.track_ids, seq.object_types.tolist(), strict=True)]
    city = City(seq.city).value
    lines = [f"{t!r},{prefix[k]}{x!r},{y!r},{city}\n"
             for t, k, x, y in zip(ts, tracks, xs, ys, strict=True)]
    return (HEADER + "\n" + "".join(lines)).encode()


def write_forecasting_csv(path: str | Path, seq: ForecastingSequence) -> None:
    """Write `seq` as a released-layout forecasting CSV (deterministic bytes, atomic)."""
    data = forecasting_csv_bytes(seq)
    atomic_write(path, lambda f: f.write(data))


# ---------------------------------------------------------------------------------------------
# Splits: a folder of CSVs or the official tarball


def split_source(root: str | Path, split: Split | str) -> Path | None:
    """Where `split` lives under a dataset root: its CSV folder, else its tarball, else None."""
    name = _split_name(split)
    folder = Path(root) / SPLIT_DIRS[name]
    if folder.is_dir():
        return folder
    tarball = Path(root) / SPLIT_TARBALLS[name]
    return tarball if tarball.is_file() else None


def _require_source(root: str | Path, split: Split | str) -> Path:
    source = split_source(root, split)
    if source is None:
        name = _split_name(split)
        raise DataError(root, f"no {name} split: neither {SPLIT_DIRS[name]}/ nor "
                              f"{SPLIT_TARBALLS[name]} exists")
    return source


def _is_split_member(name: str, split_dir: tuple[str, ...]) -> bool:
    """A member `[./][top/]<split dir>/<file>.csv` of the split's tarball."""
    parts = [p for p in name.split("/") if p not in ("", ".")]
    return (len(parts) in (len(split_dir) + 1, len(split_dir) + 2)
            and tuple(parts[-len(split_dir) - 1:-1]) == split_dir and parts[-1].endswith(".csv"))


def _tar_members(tarball: Path, split: str, with_data: bool) -> Iterator[tuple[str, bytes]]:
    """(source, bytes) of the split's CSV members, in archive order, streamed.

    Members are read one at a time (`r|` streaming mode; the member list is not kept), so memory
    stays at one CSV whatever the size of the split. Without `with_data` the bytes are empty and
    only the headers are read (the archive is still decompressed once). The gzip layer is read to
    its end, so a cut anywhere (even between members) is reported, as are CRC errors.
    """
    split_dir = tuple(SPLIT_DIRS[split].split("/"))
    try:
        with (open(tarball, "rb") as raw, gzip.GzipFile(fileobj=raw) as gz,
              tarfile.open(fileobj=gz, mode="r|") as tar):
            while (member := tar.next()) is not None:
                tar.members.clear()  # streaming mode would otherwise keep every TarInfo
                if member.isfile() and _is_split_member(member.name, split_dir):
                    data = b""
                    if with_data:
                        f = tar.extractfile(member)
                        data = f.read() if f is not None else b""
                    yield f"{tarball}:{member.name}", data
            while gz.read(1 << 20):
                pass
    except (tarfile.TarError, EOFError, zlib.error, OSError) as e:
        raise DataError(tarball, f"corrupt or truncated tarball: {e}") from e


def _folder_files(folder: Path) -> list[tuple[int | None, Path]]:
    """(id or None when the stem is not an integer, path) of the folder's CSVs, sorted by id."""
    try:
        paths = [p for p in folder.iterdir() if p.name.endswith(".csv") and p.is_file()]
    except OSError as e:
        raise DataError(folder, f"cannot list: {e.strerror or e}") from e
    ids = [(_stem_id(p.name), p) for p in paths]
    return sorted(ids, key=lambda t: (t[0] is None, t[0] or 0, t[1].name))


def _with_duplicates(entries: Iterable[tuple[str, bytes]]
                     ) -> Iterator[tuple[str, bytes, DataError | None]]:
    """Each (source, bytes) with the error of a sequence id already seen (`1.csv`, `001.csv`).

    The one duplicate-id rule of every reader (listing, `iter_raw`, validate): the first file in
    split order (folder: id then name; tarball: archive order) keeps the id, a later one is
    the problem and names the first.
    """
    seen: dict[int, str] = {}
    for source, data in entries:
        seq_id = _stem_id(source)
        first = None if seq_id is None else seen.get(seq_id)
        if first is None:
            if seq_id is not None:
                seen[seq_id] = source
            yield source, data, None
        else:
            yield source, data, DataError(source, f"duplicate sequence id {seq_id} (also {first})")


def scan_split(root: str | Path, split: Split | str
               ) -> tuple[list[SequenceRef], list[DataError]]:
    """The split's sequences sorted by id, and the problems with file names: a stem that is not
    an integer id, or an id another file of the split already has.

    For a tarball this reads every member header (one decompression pass, no CSV parsing).
    """
    source = _require_source(root, split)
    if source.is_dir():
        names: Iterable[tuple[str, bytes]] = ((str(p), b"") for _, p in _folder_files(source))
    else:
        names = _tar_members(source, _split_name(split), False)
    refs: list[SequenceRef] = []
    bad: list[DataError] = []
    for s, _, dup in _with_duplicates(names):
        seq_id = _stem_id(s)
        if seq_id is None:
            bad.append(DataError(s, "file stem is not an integer id"))
        elif dup is not None:
            bad.append(dup)
        else:
            refs.append(SequenceRef(seq_id, s))
    refs.sort(key=lambda r: (r.seq_id, r.source))
    return refs, bad


def list_sequences(root: str | Path, split: Split | str) -> list[SequenceRef]:
    """The split's sequences, sorted numerically by id (raises `DataError` on a bad file name
    or a duplicate id)."""
    refs, bad = scan_split(root, split)
    if bad:
        raise bad[0]
    return refs


def _iter_files(root: str | Path, split: Split | str
                ) -> Iterator[tuple[str, bytes, DataError | None]]:
    """(source, bytes, duplicate-id error or None) of each CSV of the split, in `iter_raw` order."""
    source = _require_source(root, split)
    if source.is_dir():
        def read(path: Path) -> bytes:
            try:
                return path.read_bytes()
            except OSError as e:
                raise DataError(path, f"cannot read: {e.strerror or e}") from e

        files: Iterable[tuple[str, bytes]] = (
            (str(path), read(path)) for _, path in _folder_files(source))
    else:
        files = _tar_members(source, _split_name(split), True)
    yield from _with_duplicates(files)


def iter_raw(root: str | Path, split: Split | str) -> Iterator[tuple[str, bytes]]:
    """(source, bytes) of every CSV of the split; raises `DataError` at a duplicate sequence id.

    A folder yields in numeric id order. A tarball yields in archive order: a gzip stream
    cannot seek, so numeric order would need the whole split in memory or one decompression
    pass per member; each sequence carries its `seq_id`, and `list_sequences` is sorted.
    """
    for source, data, dup in _iter_files(root, split):
        if dup is not None:
            raise dup
        yield source, data


def iter_split_results(root: str | Path, split: Split | str, batch_size: int = DEFAULT_BATCH
                       ) -> Iterator[list[ForecastingSequence | DataError]]:
    """Batches of per-file results (sequence or `DataError`), in `iter_raw` order; a file whose
    sequence id an earlier file has is a `DataError` result (not parsed)."""
    expected = SPLIT_STEPS[_split_name(split)]
    files = _iter_files(root, split)
    while batch := list(islice(files, batch_size)):
        parsed = iter(parse_forecasting_batch([(s, d) for s, d, dup in batch if dup is None],
                                              expected))
        yield [dup if dup is not None else next(parsed) for _, _, dup in batch]


def iter_split_batches(root: str | Path, split: Split | str, batch_size: int = DEFAULT_BATCH
                       ) -> Iterator[list[ForecastingSequence]]:
    """Batches of parsed sequences of a split (raises `DataError` at the first bad file)."""
    for results in iter_split_results(root, split, batch_size):
        for r in results:
            if isinstance(r, DataError):
                raise r
        yield results  # type: ignore[misc]


def iter_split(root: str | Path, split: Split | str) -> Iterator[ForecastingSequence]:
    """Every sequence of a split (order: see `iter_raw`; raises `DataError` on a bad file)."""
    for batch in iter_split_batches(root, split):
        yield from batch
