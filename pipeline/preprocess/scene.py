"""Scene normalisation (docs/format.md#scene-frame): AGENT-centred frame, histories, futures."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ssl_lanes.errors import DataError

from ..arrays import exclusive_cumsum
from ..constants import OBS_STEPS
from ..types import ForecastingSequence
from .config import PreprocessConfig

LAST_OBS = OBS_STEPS - 1  # step 19, Argoverse v1's "now" (cfg.obs_steps - 1 in general)


def scene_rotation(theta: float) -> np.ndarray:
    """R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]] (float64); p_scene = R(θ) (p_world − orig)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def to_scene(points: np.ndarray, orig: np.ndarray, theta: float) -> np.ndarray:
    """World points (..., 2) → scene frame (float64), as a complex product (x + iy − o)·e^{iθ}
    (several times faster than an (n, 2) @ (2, 2) matmul)."""
    z = np.ascontiguousarray(points, dtype=np.float64).view(np.complex128)
    return ((z - complex(orig[0], orig[1])) * complex(np.cos(theta), np.sin(theta))
            ).view(np.float64)


def to_world(points: np.ndarray, orig: np.ndarray, theta: float) -> np.ndarray:
    """Scene points (..., 2) → world frame: p_world = R(θ)ᵀ p_scene + orig (float64)."""
    z = np.ascontiguousarray(points, dtype=np.float64).view(np.complex128)
    return (z * complex(np.cos(theta), -np.sin(theta)) + complex(orig[0], orig[1])
            ).view(np.float64)


@dataclass(frozen=True)
class SceneActors:
    """The kept actors of one scene, AGENT first, in the AGENT-centred scene frame.

    Shapes: A kept actors. `future` / `future_valid` are None for the test split.
    """

    orig: np.ndarray  # (2,) float64 world position of the AGENT at step 19
    theta: float  # rotation angle of the scene frame, radians
    track_idcs: np.ndarray  # (A,) int32 index into the sequence's tracks (AGENT = 0, first)
    object_types: np.ndarray  # (A,) int8 ObjectType codes
    feats: np.ndarray  # (A, 20, 3) float32 [dx, dy, valid] per observed step
    ctrs: np.ndarray  # (A, 2) float32 position at step 19
    future: np.ndarray | None  # (A, 30, 2) float32 positions at steps 20..49, 0 where missing
    future_valid: np.ndarray | None  # (A, 30) bool

    @property
    def num_actors(self) -> int:
        return int(self.track_idcs.shape[0])


def _agent_heading_points(seq: ForecastingSequence, last: int = LAST_OBS
                          ) -> tuple[np.ndarray, np.ndarray]:
    """AGENT positions at steps last − 1 and last, or DataError naming the sequence's source."""
    lo, hi = np.searchsorted(seq.row_track, [0, 1])
    steps = seq.row_step[lo:hi]
    at = np.searchsorted(steps, [last - 1, last])
    for step, k in zip((last - 1, last), at, strict=True):
        if k >= steps.size or steps[k] != step:
            raise DataError(seq.source, f"AGENT track has no sample at step {step} (of "
                            f"{seq.num_steps} timestamps); steps {last - 1} and {last} define "
                            "the scene frame")
    return seq.xy[lo + at[0]], seq.xy[lo + at[1]]


def scene_frame(seq: ForecastingSequence, cfg: PreprocessConfig) -> tuple[np.ndarray, float]:
    """(orig, θ) of the sequence's scene frame, or DataError naming its source.

    orig = AGENT at step 19; v = p18 − p19; θ = π − atan2(v_y, v_x); a stationary AGENT
    (p18 = p19) gets θ = π. In general 19 is `cfg.obs_steps − 1`.
    """
    p18, p19 = _agent_heading_points(seq, cfg.obs_steps - 1)
    theta = float(np.pi - np.arctan2(p18[1] - p19[1], p18[0] - p19[0]))
    return np.array(p19, dtype=np.float64), theta


def normalise_scene(seq: ForecastingSequence, cfg: PreprocessConfig,
                    with_future: bool) -> SceneActors:
    """Scene frame, kept actors, histories and (if `with_future`) futures of one sequence.

    Frame: `scene_frame`. Actors kept: tracks with a sample at step 19 whose scene position lies
    in `cfg.pred_range`, in track order. History = the longest run of consecutive steps ending
    at 19. Rows at steps beyond the stored window (≥ 20 without future, ≥ 50 with) are ignored.
    Step numbers are Argoverse v1's: in general 19 is `cfg.obs_steps − 1`, 20 `cfg.obs_steps`
    and 50 `cfg.obs_steps + cfg.future_steps` (Argoverse 2: 49, 50, 110).
    """
    return normalise_scenes([seq], cfg, with_future)[0]


def normalise_scenes(seqs: Sequence[ForecastingSequence], cfg: PreprocessConfig,
                     with_future: bool,
                     frames: Sequence[tuple[np.ndarray, float]] | None = None
                     ) -> list[SceneActors]:
    """`normalise_scene` of many sequences with the numpy work done once for all of them.

    `frames`: their `scene_frame`s if already known. Raises the first sequence's DataError.
    """
    if frames is None:
        frames = [scene_frame(seq, cfg) for seq in seqs]
    n = len(seqs)
    obs_steps = cfg.obs_steps
    last = obs_steps - 1
    orig = np.array([f[0] for f in frames], dtype=np.float64).reshape(n, 2)
    theta = np.array([f[1] for f in frames], dtype=np.float64)
    width = obs_steps + cfg.future_steps if with_future else obs_steps

    num_tracks = np.array([seq.num_tracks for seq in seqs], dtype=np.int64)
    num_rows = np.array([seq.row_track.size for seq in seqs], dtype=np.int64)
    track_base = exclusive_cumsum(num_tracks)
    row_scene = np.repeat(np.arange(n), num_rows)
    tracks = (np.concatenate([seq.row_track for seq in seqs]).astype(np.int64)
              + np.take(track_base, row_scene)) if n else np.zeros(0, dtype=np.int64)
    steps = np.concatenate([seq.row_step for seq in seqs]) if n else np.zeros(0, np.int16)
    xy = np.concatenate([seq.xy for seq in seqs]) if n else np.zeros((0, 2))
    inside = steps < width
    if not inside.all():
        tracks, steps, xy, row_scene = tracks[inside], steps[inside], xy[inside], row_scene[inside]
    # to_scene with each row's own frame: (x + iy − o)·e^{iθ}
    o = np.ascontiguousarray(orig).view(np.complex128)[:, 0]
    rot = np.empty(n, dtype=np.complex128)
    rot.real, rot.imag = np.cos(theta), np.sin(theta)
    z = np.ascontiguousarray(xy).view(np.complex128)[:, 0]
    pos = np.zeros((int(num_tracks.sum()), width, 2))
    valid = np.zeros((int(num_tracks.sum()), width), dtype=bool)
    pos[tracks, steps] = ((z - np.take(o, row_scene)) * np.take(rot, row_scene)
                          )[:, None].view(np.float64)
    valid[tracks, steps] = True

    x_min, x_max, y_min, y_max = cfg.pred_range
    now = pos[:, last]
    keep = (valid[:, last] & (now[:, 0] >= x_min) & (now[:, 0] <= x_max)
            & (now[:, 1] >= y_min) & (now[:, 1] <= y_max))
    idx = np.flatnonzero(keep)
    pos = np.take(pos, idx, axis=0)
    valid = np.take(valid, idx, axis=0)

    # run[t] = steps t..19 all valid: the history run ending at 19
    run = np.logical_and.accumulate(valid[:, last::-1], axis=1)[:, ::-1]
    hist = pos[:, :obs_steps]
    feats = np.zeros((idx.size, obs_steps, 3), dtype=np.float32)
    feats[:, 1:, :2] = (hist[:, 1:] - hist[:, :-1]) * run[:, :-1, None]
    feats[:, :, 2] = run

    future = future_valid = None
    if with_future:
        future_valid = np.ascontiguousarray(valid[:, obs_steps:])
        future = pos[:, obs_steps:].astype(np.float32)
    types = np.concatenate([seq.object_types for seq in seqs]) if n else np.zeros(0, np.int8)
    object_types = np.take(types, idx).astype(np.int8)
    ctrs = pos[:, last].astype(np.float32)
    cut = np.searchsorted(idx, np.append(track_base, num_tracks.sum()))
    local = (idx - np.repeat(track_base, np.diff(cut))).astype(np.int32)
    out = []
    for s in range(n):
        a, b = int(cut[s]), int(cut[s + 1])
        out.append(SceneActors(
            orig=orig[s], theta=frames[s][1], track_idcs=local[a:b],
            object_types=object_types[a:b], feats=feats[a:b], ctrs=ctrs[a:b],
            future=None if future is None else future[a:b],
            future_valid=None if future_valid is None else future_valid[a:b],
        ))
    return out
