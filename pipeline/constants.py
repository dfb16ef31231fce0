"""Argoverse v1 constants, in one place (see docs/format.md#argoverse-v1-input-files)."""

from __future__ import annotations

from typing import Final

CSV_COLUMNS: Final = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")

SAMPLING_HZ: Final = 10
#: Largest |X| or |Y| (metres) a city-frame coordinate may have; the released cities span a few
#: km, and anything beyond is a corrupt value (and would overflow float32 past 3.4e38).
MAX_ABS_COORD: Final = 1e6
OBS_STEPS: Final = 20          # 2 s observed
PRED_STEPS: Final = 30         # 3 s future
TOTAL_STEPS: Final = OBS_STEPS + PRED_STEPS

SPLITS: Final = ("train", "val", "test")
#: Folder inside a dataset root (and inside the tarball) holding each split's CSVs.
SPLIT_DIRS: Final = {"train": "train/data", "val": "val/data", "test": "test_obs/data"}
SPLIT_TARBALLS: Final = {
    "train": "forecasting_train_v1.1.tar.gz",
    "val": "forecasting_val_v1.1.tar.gz",
    "test": "forecasting_test_v1.1.tar.gz",
}
#: Number of timestamps a sequence of each split carries.
SPLIT_STEPS: Final = {"train": TOTAL_STEPS, "val": TOTAL_STEPS, "test": OBS_STEPS}
#: Released split sizes, for progress bars and sanity checks on real data.
RELEASED_SPLIT_SIZES: Final = {"train": 205_942, "val": 39_472, "test": 78_143}

MAP_DIR: Final = "map_files"
CITY_MAP_IDS: Final = {"MIA": 10316, "PIT": 10314}
#: Half of the 3.8 m lane width argoverse-api uses to hallucinate lane polygons.
HALLUC_HALF_WIDTH: Final = 1.9

AV_TRACK_ID: Final = "00000000-0000-0000-0000-000000000000"


def vector_map_name(city: str) -> str:
    return f"pruned_argoverse_{city}_{CITY_MAP_IDS[city]}_vector_map.xml"


def tableidx_name(city: str) -> str:
    return f"{city}_{CITY_MAP_IDS[city]}_tableidx_to_laneid_map.json"


def halluc_bbox_name(city: str) -> str:
    return f"{city}_{CITY_MAP_IDS[city]}_halluc_bbox_table.npy"
