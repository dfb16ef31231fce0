"""Scene normalisation (docs/format.md#scene-frame): frame, actors, histories, futures, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.pipeline.preprocess import (
    PreprocessConfig,
    normalise_scene,
    scene_rotation,
    to_scene,
    to_world,
)
from ssl_lanes.pipeline.types import ForecastingSequence, ObjectType
from ssl_lanes.testing import make_sequence, random_city_map, random_sequence

CFG = PreprocessConfig()
STEPS = np.arange(50)


def agent_track(heading: float = 0.0, speed: float = 1.0, origin=(0.0, 0.0)):
    """AGENT at `origin` at step 19, moving with `speed` m/step along `heading`."""
    d = np.array([math.cos(heading), math.sin(heading)])
    return ("agent", ObjectType.AGENT, STEPS, np.asarray(origin) + np.outer(STEPS - 19, d) * speed)


def test_frame_puts_agent_on_plus_x() -> None:
    for heading in (0.0, 0.3, 2.0, -2.5, math.pi):
        seq = make_sequence([agent_track(heading, 2.0, origin=(300.0, -40.0))])
        a = normalise_scene(seq, CFG, True)
        assert a.orig.tolist() == [300.0, -40.0]
        np.testing.assert_allclose(a.feats[0, 1:, :2], np.tile([2.0, 0.0], (19, 1)), atol=1e-5)
        np.testing.assert_allclose(a.future[0, :, 0], 2.0 * np.arange(1, 31), atol=1e-4)
        np.testing.assert_allclose(a.future[0, :, 1], 0, atol=1e-4)
        # +y is the AGENT's left
        left = np.array([-math.sin(heading), math.cos(heading)])
        np.testing.assert_allclose(to_scene(a.orig + left, a.orig, a.theta), [0, 1], atol=1e-12)
        np.testing.assert_allclose(to_world([[0.0, 1.0]], a.orig, a.theta), [a.orig + left])


def test_to_scene_is_the_rotation_matrix_form() -> None:
    rng = np.random.default_rng(0)
    p, orig = rng.normal(0, 1000, (7, 3, 2)), rng.normal(0, 1000, 2)
    for theta in (0.0, 1.0, -2.9):
        want = (p - orig) @ scene_rotation(theta).T
        np.testing.assert_allclose(to_scene(p, orig, theta), want, atol=1e-9)
        np.testing.assert_allclose(to_world(want, orig, theta), p, atol=1e-9)


def test_literal_actors() -> None:
    """AGENT along +x (scene = world); one gapped track, one late, one out of range, one
    without step 19."""
    gap_steps = np.array([0, 1, 2, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 22, 40])
    gap_xy = np.stack([gap_steps * 1.0, np.full(gap_steps.size, 5.0)], axis=1)
    late = np.arange(17, 25)
    seq = make_sequence([
        agent_track(),
        ("b-gap", ObjectType.OTHERS, gap_steps, gap_xy),
        ("c-late", ObjectType.AV, late, np.stack([np.zeros(8), -2.0 * late], axis=1)),
        ("d-far", ObjectType.OTHERS, STEPS, np.stack([STEPS * 0 + 100.5, STEPS * 0.0], 1)),
        ("e-edge", ObjectType.OTHERS, STEPS[:20], np.tile([100.0, -100.0], (20, 1))),
        ("f-no19", ObjectType.OTHERS, STEPS[:19], np.zeros((19, 2))),
    ])
    a = normalise_scene(seq, CFG, True)
    assert a.track_idcs.tolist() == [0, 1, 2, 4] and a.track_idcs.dtype == np.int32
    assert a.object_types.tolist() == [0, 2, 1, 2] and a.object_types.dtype == np.int8
    assert a.feats.shape == (4, 20, 3) and a.feats.dtype == np.float32
    np.testing.assert_array_equal(a.ctrs, [[0, 0], [19, 5], [0, -38], [100, -100]])
    # gapped track: only the run 5..19 counts; its first step has displacement 0
    want = np.zeros((20, 3))
    want[5:, 2] = 1
    want[6:, 0] = 1
    np.testing.assert_array_equal(a.feats[1], want)
    want = np.zeros((20, 3))
    want[17:, 2] = 1
    want[18:, 1] = -2
    np.testing.assert_array_equal(a.feats[2], want)
    np.testing.assert_array_equal(a.feats[3, :, 2], np.ones(20))
    np.testing.assert_array_equal(a.feats[3, :, :2], 0)
    # futures: positions (scene frame) where sampled, else 0 and invalid
    assert a.future.shape == (4, 30, 2) and a.future_valid.dtype == np.bool_
    assert np.flatnonzero(a.future_valid[1]).tolist() == [2, 20]
    np.testing.assert_array_equal(a.future[1, [2, 20]], [[22, 5], [40, 5]])
    np.testing.assert_array_equal(a.future[1, ~a.future_valid[1]], 0)
    assert np.flatnonzero(a.future_valid[2]).tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(a.future[2, :5, 1], -2.0 * np.arange(20, 25))
    assert not a.future_valid[3].any()


def test_test_split_has_no_future() -> None:
    seq = make_sequence([("agent", ObjectType.AGENT, STEPS[:20],
                          np.stack([STEPS[:20] * 1.0, STEPS[:20] * 0.0], 1))], num_steps=20)
    a = normalise_scene(seq, CFG, False)
    assert a.future is None and a.future_valid is None
    assert a.feats.shape == (1, 20, 3)
    # a train sequence read without future ignores its future rows
    b = normalise_scene(make_sequence([agent_track()]), CFG, False)
    assert b.future is None
    np.testing.assert_array_equal(b.feats, a.feats)


@pytest.mark.parametrize("missing", [18, 19])
def test_agent_without_heading_steps_is_a_data_error(missing: int) -> None:
    keep = STEPS != missing
    tid, kind, steps, xy = agent_track()
    seq = make_sequence([(tid, kind, steps[keep], xy[keep])], source="train/data/123.csv")
    with pytest.raises(DataError, match=f"123.csv: AGENT track has no sample at step {missing}"):
        normalise_scene(seq, CFG, True)


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        PreprocessConfig(pred_range=(100.0, -100.0, -100.0, 100.0))
    with pytest.raises(ConfigError):
        PreprocessConfig(pred_range=(10.0, 100.0, -100.0, 100.0))  # AGENT outside
    with pytest.raises(ConfigError):
        PreprocessConfig(num_scales=0)


def reference_actors(seq: ForecastingSequence, cfg: PreprocessConfig):
    """Track-by-track loops in the style of the reference's get_obj_feats."""
    steps, xy = seq.track_xy(0)
    orig = xy[steps == 19][0]
    pre = xy[steps == 18][0] - orig
    theta = np.pi - np.arctan2(pre[1], pre[0])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    x_min, x_max, y_min, y_max = cfg.pred_range
    out = []
    for k in range(seq.num_tracks):
        steps, xy = seq.track_xy(k)
        if 19 not in steps:
            continue
        fut = np.zeros((30, 2))
        fut_valid = np.zeros(30, bool)
        m = (steps >= 20) & (steps < 50)
        fut[steps[m] - 20] = (xy[m] - orig) @ rot.T
        fut_valid[steps[m] - 20] = True
        obs = steps < 20
        s, p = steps[obs], xy[obs]
        i = next(i for i in range(len(s)) if s[i] == 19 - (len(s) - 1) + i)
        s, p = s[i:], p[i:]
        feat = np.zeros((20, 3))
        feat[s, :2] = (p - orig) @ rot.T
        feat[s, 2] = 1.0
        if not (x_min <= feat[-1, 0] <= x_max and y_min <= feat[-1, 1] <= y_max):
            continue
        ctr = feat[-1, :2].copy()
        feat[1:, :2] -= feat[:-1, :2].copy()
        feat[s[0], :2] = 0
        out.append((k, feat, ctr, fut, fut_valid))
    return out


@pytest.mark.parametrize("seed", range(10))
def test_random_sequences_match_loop_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = random_city_map(rng, n_streets=2, block=60.0)
    seq = random_sequence(rng, m, n_tracks=40, spread=150.0, seq_id=seed)
    a = normalise_scene(seq, CFG, True)
    ref = reference_actors(seq, CFG)
    assert a.track_idcs.tolist() == [r[0] for r in ref]
    assert 1 < a.num_actors < seq.num_tracks
    np.testing.assert_allclose(a.feats, [r[1] for r in ref], atol=1e-4)
    np.testing.assert_allclose(a.ctrs, [r[2] for r in ref], atol=1e-4)
    np.testing.assert_allclose(a.future, [r[3] for r in ref], atol=1e-4)
    np.testing.assert_array_equal(a.future_valid, [r[4] for r in ref])
