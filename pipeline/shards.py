"""The Parquet shard format: one row per scene, flat typed lists, versioned schema.

Every per-scene array is stored flattened as `list<primitive>`; its shape comes back from the
schema below (`item_shape`) and the list length, so a reader gets numpy views of one contiguous
buffer per column and row group — no nested lists, no Python objects. Edge lists hold (u, v)
pairs, "u receives a message from v", indices into the scene's nodes (lane-level pair lists:
into the scene's lanes), stored planar: a scene's E pairs as u_0..u_{E-1}, v_0..v_{E-1}.
Dilated edges are stored per scale s as `pre_s` / `suc_s`: walks of exactly 2**s steps
(docs/format.md#dilated-edges). Floats use BYTE_STREAM_SPLIT, integers DELTA_BINARY_PACKED, zstd.

Column order and writer options are fixed and no timestamps are written, so the same scenes give
byte-identical files for the same package versions.

The history / future item shapes are a function of the dataset (`ShardLayout`): Argoverse v1
shards (20 observed, 30 future steps) carry no layout metadata, so their bytes are those of schema
version 1 before layouts existed; any other layout writes `ssl_lanes.obs_steps` /
`ssl_lanes.future_steps` into the file metadata, and its optional columns (AV2: the scalar
`scenario_id`, per-actor `object_classes` and `categories`) after the standard ones.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ssl_lanes.errors import DataError
from ssl_lanes.files import AtomicFile

SCHEMA_VERSION = "1"
NUM_SCALES = 6  # stored dilation scales; PreprocessConfig.num_scales must match


@dataclass(frozen=True)
class Column:
    """One per-scene array column: arrow value type and the shape of one item."""

    name: str
    value_type: pa.DataType
    item_shape: tuple[int, ...] = ()
    nullable: bool = False  # only futures: null on the test split
    doc: str = ""
    #: (E, 2) index pairs stored planar per scene — all u, then all v — so that Parquet's delta
    #: encoding sees the sorted u run and the v ≈ u run (≈ 7 % smaller shards than interleaved).
    planar: bool = False


def _edge(name: str, doc: str) -> Column:
    return Column(name, pa.int32(), (2,), doc=doc, planar=True)


ARRAY_COLUMNS: tuple[Column, ...] = (
    Column("track_ids", pa.string(), doc="(A,) TRACK_ID; AGENT first"),
    Column("object_types", pa.int8(), doc="(A,) ObjectType code"),
    Column("feats", pa.float32(), (20, 3), doc="(A, 20, 3) history [dx, dy, valid], scene frame"),
    Column("ctrs", pa.float32(), (2,), doc="(A, 2) position at step 19, scene frame"),
    Column("future", pa.float32(), (30, 2), True, "(A, 30, 2) steps 20..49, scene frame"),
    Column("future_valid", pa.bool_(), (30,), True, "(A, 30) validity of `future`"),
    Column("lane_ids", pa.int64(), doc="(L,) map lane ids, table-row order"),
    Column("node_ctrs", pa.float32(), (2,), doc="(N, 2) segment midpoints"),
    Column("node_feats", pa.float32(), (2,), doc="(N, 2) segment vectors"),
    Column("turn", pa.bool_(), (2,), doc="(N, 2) [turns left, turns right]"),
    Column("control", pa.bool_(), doc="(N,) has_traffic_control"),
    Column("intersect", pa.bool_(), doc="(N,) is_intersection"),
    Column("lane_idcs", pa.int32(), doc="(N,) index of the node's lane in lane_ids"),
    Column("d2i", pa.int16(), doc="(N,) lane-level hops to the nearest intersection, -1 = none"),
    _edge("pre_pairs", "(P, 2) lane j is lane i's predecessor"),
    _edge("suc_pairs", "(P, 2) lane j is lane i's successor"),
    _edge("left_pairs", "(P, 2) lane j is lane i's left neighbour"),
    _edge("right_pairs", "(P, 2) lane j is lane i's right neighbour"),
    *(_edge(f"pre_{s}", f"(E, 2) node pre edges, {2**s}-step walks") for s in range(NUM_SCALES)),
    *(_edge(f"suc_{s}", f"(E, 2) node suc edges, {2**s}-step walks") for s in range(NUM_SCALES)),
    _edge("left", "(E, 2) node-level left neighbour edges"),
    _edge("right", "(E, 2) node-level right neighbour edges"),
)
SCALAR_FIELDS: tuple[pa.Field, ...] = (
    pa.field("seq_id", pa.int64(), nullable=False),
    pa.field("city", pa.string(), nullable=False),
    pa.field("orig", pa.list_(pa.float64(), 2), nullable=False),
    pa.field("theta", pa.float64(), nullable=False),
)
#: Optional scalar columns (string per scene) a layout may add after `SCALAR_FIELDS`.
SCENE_ATTR_FIELDS: dict[str, pa.Field] = {
    "scenario_id": pa.field("scenario_id", pa.string(), nullable=False),
}
#: Optional per-actor columns (one int8 code per kept actor) a layout may add after ARRAY_COLUMNS.
ACTOR_ATTR_COLUMNS: dict[str, Column] = {
    "object_classes": Column("object_classes", pa.int8(),
                             doc="(A,) AV2 object_type code (Av2ObjectType)"),
    "categories": Column("categories", pa.int8(), doc="(A,) AV2 track category (TrackCategory)"),
}
_OBS_KEY, _FUTURE_KEY = b"ssl_lanes.obs_steps", b"ssl_lanes.future_steps"


@dataclass(frozen=True)
class ShardLayout:
    """What a dataset's shards hold: history / future lengths and optional columns."""

    obs_steps: int = 20
    future_steps: int = 30
    scene_attrs: tuple[str, ...] = ()  # names in SCENE_ATTR_FIELDS
    actor_attrs: tuple[str, ...] = ()  # names in ACTOR_ATTR_COLUMNS

    def __post_init__(self) -> None:
        if self.obs_steps < 2 or self.future_steps < 1:
            raise ValueError(f"shard layout needs obs_steps >= 2 and future_steps >= 1, got "
                             f"{self.obs_steps} / {self.future_steps}")
        unknown = [n for n in self.scene_attrs if n not in SCENE_ATTR_FIELDS] + [
            n for n in self.actor_attrs if n not in ACTOR_ATTR_COLUMNS]
        if unknown:
            raise ValueError(f"shard layout: unknown optional column(s) {', '.join(unknown)}")

    @property
    def scalar_fields(self) -> tuple[pa.Field, ...]:
        return (*SCALAR_FIELDS, *(SCENE_ATTR_FIELDS[n] for n in self.scene_attrs))

    @property
    def array_columns(self) -> tuple[Column, ...]:
        """ARRAY_COLUMNS with this layout's history / future shapes, then the actor extras."""
        shapes = {"feats": (self.obs_steps, 3), "future": (self.future_steps, 2),
                  "future_valid": (self.future_steps,)}
        cols = tuple(replace(c, item_shape=shapes[c.name]) if c.name in shapes else c
                     for c in ARRAY_COLUMNS)
        return (*cols, *(ACTOR_ATTR_COLUMNS[n] for n in self.actor_attrs))

    def schema(self) -> pa.Schema:
        meta = {"ssl_lanes.shard_schema_version": SCHEMA_VERSION}
        if (self.obs_steps, self.future_steps) != (20, 30):
            meta.update({_OBS_KEY.decode(): str(self.obs_steps),
                         _FUTURE_KEY.decode(): str(self.future_steps)})
        return pa.schema(
            [*self.scalar_fields,
             *(pa.field(c.name, pa.list_(c.value_type), nullable=c.nullable)
               for c in self.array_columns)],
            metadata=meta)

    @classmethod
    def of_schema(cls, schema: pa.Schema) -> ShardLayout:
        """The layout a shard file's schema (metadata and column names) was written with."""
        meta = schema.metadata or {}
        names = set(schema.names)
        return cls(obs_steps=int(meta.get(_OBS_KEY, b"20")),
                   future_steps=int(meta.get(_FUTURE_KEY, b"30")),
                   scene_attrs=tuple(n for n in SCENE_ATTR_FIELDS if n in names),
                   actor_attrs=tuple(n for n in ACTOR_ATTR_COLUMNS if n in names))


#: Argoverse v1: 20 observed and 30 future steps, no optional columns.
V1_LAYOUT = ShardLayout()
SCHEMA = V1_LAYOUT.schema()


def _encoding(columns: Sequence[Column]) -> dict[str, str]:
    return {f"{c.name}.list.element": "BYTE_STREAM_SPLIT" if pa.types.is_floating(c.value_type)
            else "DELTA_BINARY_PACKED"
            for c in columns if pa.types.is_floating(c.value_type)
            or pa.types.is_integer(c.value_type)}


_ENCODING = _encoding(ARRAY_COLUMNS)


def _list_array(chunks: Sequence[np.ndarray | None], value_type: pa.DataType,
                planar: bool = False) -> pa.Array:
    """A list<value_type> array from per-scene arrays (flattened), None → null.

    One concatenation per column: planar (E, 2) chunks contribute their two columns in turn.
    """
    present = [c for c in chunks if c is not None]
    lengths = np.fromiter((0 if c is None else c.size for c in chunks), np.int64, len(chunks))
    offsets = np.zeros(len(chunks) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    if planar:
        pieces = [x for c in present for x in (c[:, 0], c[:, 1])]
    else:
        pieces = [c.reshape(-1) for c in present]
    dtype = value_type.to_pandas_dtype()
    values = np.concatenate(pieces).astype(dtype, copy=False) if pieces else np.zeros(0, dtype)
    mask = None
    if len(present) < len(chunks):
        mask = pa.array([c is None for c in chunks], type=pa.bool_())
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, type=value_type),
                                    mask=mask)


def scenes_table(scalars: Mapping[str, Sequence], arrays: Sequence[Mapping[str, object]],
                 layout: ShardLayout = V1_LAYOUT) -> pa.Table:
    """One Arrow table (a row group) of scenes given as columns.

    `scalars` maps each of `layout.scalar_fields` (seq_id, city, orig, theta, then the layout's
    scene attributes) to one value per scene; `arrays[i]` maps every `layout.array_columns` name
    to scene i's array in the documented shape (`track_ids`: a sequence of str; `future` /
    `future_valid`: None on the test split).
    """
    n = len(arrays)
    if any(len(scalars[f.name]) != n for f in layout.scalar_fields):
        raise ValueError("scenes_table: every scalar column needs one value per scene")
    cols: list[pa.Array] = [
        pa.array(scalars["seq_id"], pa.int64()),
        pa.array(scalars["city"], pa.string()),
        pa.FixedSizeListArray.from_arrays(
            pa.array(np.concatenate([np.asarray(o, np.float64) for o in scalars["orig"]])
                     if n else np.zeros(0), pa.float64()), 2),
        pa.array(scalars["theta"], pa.float64()),
        *(pa.array(scalars[name], pa.string()) for name in layout.scene_attrs),
    ]
    for c in layout.array_columns:
        if c.name == "track_ids":
            cols.append(pa.array([list(a["track_ids"]) for a in arrays], pa.list_(pa.string())))
        else:
            cols.append(_list_array([a[c.name] for a in arrays], c.value_type, c.planar))
    return pa.Table.from_arrays(cols, schema=SCHEMA if layout == V1_LAYOUT else layout.schema())


class ShardWriter:
    """Streams row groups into `path` under a temporary name (`ssl_lanes.files.AtomicFile`);
    `close()` renames it into place, `abort()` removes it."""

    def __init__(self, path: str | Path, compression_level: int = 3,
                 layout: ShardLayout = V1_LAYOUT) -> None:
        self.path = Path(path)
        self._file = AtomicFile(self.path)
        v1 = layout == V1_LAYOUT
        self._writer = pq.ParquetWriter(
            self._file.file, SCHEMA if v1 else layout.schema(), compression="zstd",
            compression_level=compression_level,
            use_dictionary=False, write_statistics=["seq_id", "city", "theta"],
            column_encoding=_ENCODING if v1 else _encoding(layout.array_columns),
        )
        self.rows = 0

    def write(self, table: pa.Table) -> None:
        self._writer.write_table(table, row_group_size=max(1, table.num_rows))
        self.rows += table.num_rows

    def close(self) -> None:
        self._writer.close()
        self._file.commit()

    def abort(self) -> None:
        self._writer.close()
        self._file.abort()


@dataclass(frozen=True)
class ShardRows:
    """One row group, columnar: flat numpy values and per-scene offsets (in items) per column."""

    seq_id: np.ndarray
    city: list[str]
    orig: np.ndarray  # (B, 2) float64
    theta: np.ndarray  # (B,) float64
    values: dict[str, np.ndarray]  # column → (total items, *item_shape); planar ones flat
    offsets: dict[str, np.ndarray]  # column → (B + 1,) int64 item offsets
    #: The layout's scene attributes (e.g. AV2 `scenario_id`) that were read, one str per scene.
    attrs: dict[str, list[str]] = field(default_factory=dict)
    layout: ShardLayout = V1_LAYOUT

    def __len__(self) -> int:
        return int(self.seq_id.shape[0])

    def scene(self, i: int) -> dict[str, np.ndarray]:
        """Scene i's arrays as views (futures are absent on the test split)."""
        out = {"seq_id": self.seq_id[i], "orig": self.orig[i], "theta": self.theta[i]}
        for name, v in self.values.items():
            o = self.offsets[name]
            if name in _PLANAR:
                out[name] = v[2 * o[i]:2 * o[i + 1]].reshape(2, -1).T
            else:
                out[name] = v[o[i]:o[i + 1]]
        out["city"] = self.city[i]
        for name, v in self.attrs.items():
            out[name] = v[i]
        return out


_PLANAR = frozenset(c.name for c in ARRAY_COLUMNS if c.planar)


def _columnar(table: pa.Table) -> ShardRows:
    values, offsets = {}, {}
    layout = ShardLayout.of_schema(table.schema)
    for c in layout.array_columns:
        if c.name not in table.column_names:
            continue
        arr = table.column(c.name).combine_chunks()
        if arr.null_count == len(arr) and c.nullable:
            continue
        off = arr.offsets.to_numpy().astype(np.int64)
        flat = arr.values.to_numpy(zero_copy_only=False)
        base = off[0]
        flat = flat[base:off[-1]]
        size = int(np.prod(c.item_shape, dtype=np.int64))
        planar_or_scalar = size == 1 or c.planar
        values[c.name] = flat if planar_or_scalar else flat.reshape(-1, *c.item_shape)
        offsets[c.name] = (off - base) // size
    orig = table.column("orig").combine_chunks().values.to_numpy().reshape(-1, 2)
    return ShardRows(
        seq_id=table.column("seq_id").to_numpy(), city=table.column("city").to_pylist(),
        orig=orig, theta=table.column("theta").to_numpy(), values=values, offsets=offsets,
        attrs={n: table.column(n).to_pylist() for n in layout.scene_attrs
               if n in table.column_names},
        layout=layout,
    )


def check_schema(path: str | Path, pf: pq.ParquetFile) -> None:
    meta = pf.schema_arrow.metadata or {}
    version = meta.get(b"ssl_lanes.shard_schema_version", b"").decode()
    if version != SCHEMA_VERSION:
        raise DataError(path, f"shard schema version {version or 'missing'!s}, this code reads "
                              f"{SCHEMA_VERSION}: re-run preprocessing")
    try:
        ShardLayout.of_schema(pf.schema_arrow)
    except ValueError as exc:
        raise DataError(path, f"bad shard layout metadata ({exc})") from None


def shard_layout(path: str | Path) -> ShardLayout:
    """The layout of one shard file (DataError if it is not a readable shard)."""
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(path, f"not a readable Parquet shard ({exc})") from None
    check_schema(path, pf)
    return ShardLayout.of_schema(pf.schema_arrow)


def read_row_group(pf: pq.ParquetFile, index: int, columns: Sequence[str] | None = None
                   ) -> ShardRows:
    """Row group `index` of an open shard, columnar (`columns`: None = all)."""
    return _columnar(pf.read_row_group(index, columns=columns))


def iter_shard(path: str | Path, columns: Sequence[str] | None = None) -> Iterator[ShardRows]:
    """The row groups of one shard file (optionally only some array columns)."""
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(path, f"not a readable Parquet shard ({exc})") from None
    check_schema(path, pf)
    wanted = None
    if columns is not None:
        scalars = [f.name for f in ShardLayout.of_schema(pf.schema_arrow).scalar_fields]
        wanted = scalars + [c for c in columns if c not in set(scalars)]
    for i in range(pf.num_row_groups):
        yield read_row_group(pf, i, wanted)


def shard_paths(folder: str | Path) -> list[Path]:
    """The shard files of one split folder, in order."""
    return sorted(Path(folder).glob("part-*.parquet"))


def iter_scenes(folder: str | Path, columns: Sequence[str] | None = None
                ) -> Iterator[dict[str, np.ndarray]]:
    """Every scene of a split folder as a dict of numpy views, in shard order."""
    for path in shard_paths(folder):
        for rows in iter_shard(path, columns):
            for i in range(len(rows)):
                yield rows.scene(i)
