"""Small vectorised numpy helpers shared by the synthetic generator and preprocessing (they sit
below both, so neither imports the other)."""

from __future__ import annotations

import numpy as np


def concat_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of `arange(s, s + n)` for each (s, n), as int64, without a Python loop."""
    lengths = np.asarray(lengths, dtype=np.int64)
    ends = np.cumsum(lengths)
    shift = np.repeat(np.asarray(starts, dtype=np.int64) - (ends - lengths), lengths)
    return np.arange(int(ends[-1]) if ends.size else 0, dtype=np.int64) + shift


def run_starts(values: np.ndarray) -> np.ndarray:
    """(n,) bool: True where a run of equal consecutive values begins (always at index 0)."""
    out = np.empty(values.size, dtype=bool)
    if values.size:
        out[0] = True
        np.not_equal(values[1:], values[:-1], out=out[1:])
    return out


def sorted_unique(keys: np.ndarray) -> np.ndarray:
    """Sorted distinct values of a 1-D integer array (sort + mask; faster than np.unique here)."""
    keys = np.sort(keys)
    if keys.size < 2:
        return keys
    return keys[run_starts(keys)]


def exclusive_cumsum(counts: np.ndarray) -> np.ndarray:
    """Start offset of each group given the group sizes (int64)."""
    out = np.zeros(counts.size, dtype=np.int64)
    np.cumsum(counts[:-1], out=out[1:])
    return out
