"""The label files of the `maneuvers` stage (docs/labels.md#maneuvers): schema, codes, reader.

`OUT/<split>.parquet` holds one row per scene, sorted by seq_id: `maneuver` (a `Maneuver` code,
index into CLASS_NAMES; -1 = no full AGENT future), `group` (0 longitudinal, 1 lateral, -1), the
AGENT endpoint, the lane-change rule's result and the synthetic generator's `truth` (-1 where the
root has no ground_truth.csv). The training side imports this module only.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ssl_lanes.errors import DataError

from ..types import Maneuver

FORMAT_VERSION = "2"  # 2: the `truth` column

NONE = -1  # label / group of a scene without a full AGENT future
GROUP_LONGITUDINAL, GROUP_LATERAL = 0, 1
GROUP_NAMES = ("longitudinal", "lateral")
#: Cluster names of each group in centre order (ascending x; descending y).
LONGITUDINAL = (Maneuver.DECELERATE, Maneuver.MAINTAIN_SPEED, Maneuver.ACCELERATE)
LATERAL = (Maneuver.TURN_LEFT, Maneuver.TURN_RIGHT)
CLASS_NAMES = tuple(m.name.lower() for m in Maneuver)  # index = Maneuver code

OUTPUT_SCHEMA = pa.schema(
    [pa.field("seq_id", pa.int64(), nullable=False),
     pa.field("maneuver", pa.int8(), nullable=False),
     pa.field("group", pa.int8(), nullable=False),
     pa.field("endpoint_x", pa.float32(), nullable=False),
     pa.field("endpoint_y", pa.float32(), nullable=False),
     pa.field("lane_change", pa.bool_(), nullable=False),
     # the generator's true maneuver where the root has ground_truth.csv (synthetic), else -1
     pa.field("truth", pa.int8(), nullable=False)],
    metadata={"ssl_lanes.maneuvers_version": FORMAT_VERSION},
)


def read_labels(out_dir: str | Path, split: str) -> pa.Table:
    """One split's labels table as written by the stage (sorted by seq_id)."""
    path = Path(out_dir) / f"{split}.parquet"
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(path, f"not a readable maneuver label file ({exc})") from None
    if table.schema.remove_metadata() != OUTPUT_SCHEMA.remove_metadata():
        raise DataError(path, "unexpected columns: re-run `ssl-lanes maneuvers`")
    return table
