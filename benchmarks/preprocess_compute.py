"""Per-scene preprocessing compute cost (no I/O), by phase, on dense synthetic scenes.

Maps: `pipeline.synth.roads.generate_city` with the "dense" profile when available, else the
random street grid of `ssl_lanes/testing.py` tuned to ~1,150 nodes per scene. Scenes: an AGENT on
a random lane plus ~30 other tracks. Prints ms/scene per phase of the batched path the stage
takes (`preprocess_scenes`: `record.CHUNK` scenes of one map per pass, lane query through a
`MapQuery`), its total, and `preprocess_scene` called scene by scene.

    python benchmarks/preprocess_compute.py [--scenes 200] [--maps synth|grid] [--nodes 1000 1300]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ssl_lanes.pipeline.preprocess import (
    MapQuery,
    PreprocessConfig,
    d2i_labels,
    preprocess_scene,
    preprocess_scenes,
)
from ssl_lanes.pipeline.preprocess import lane_graph as lg
from ssl_lanes.pipeline.preprocess.record import CHUNK
from ssl_lanes.pipeline.preprocess.scene import normalise_scenes, scene_frame
from ssl_lanes.pipeline.types import City, CityMap
from ssl_lanes.testing import random_city_map, random_sequence

PHASES = ("normalise", "lane query", "nodes", "lane pairs", "dilation", "left/right", "d2i",
          "split")


def dense_maps(rng: np.random.Generator, kind: str) -> tuple[str, list[CityMap]]:
    try:
        if kind == "grid":
            raise ImportError
        from ssl_lanes.pipeline.synth.profiles import PROFILES
        from ssl_lanes.pipeline.synth.roads import generate_city
    except ImportError:
        return "random grid (ssl_lanes/testing.py)", [random_city_map(
            rng, n_streets=8, block=100.0, pieces=3, max_lanes=2, turn_prob=0.6)]
    profile = PROFILES["dense"].roads
    return "synth.roads dense", [CityMap.from_segments(c, generate_city(c, profile, rng))
                                 for c in (City.MIA, City.PIT)]


def phase_times(seqs: list, query: MapQuery, cfg: PreprocessConfig) -> np.ndarray:
    """Seconds per phase for scenes of one map (the steps of preprocess_scenes, one by one)."""
    m = query.city_map
    t = [time.perf_counter()]
    frames = [scene_frame(s, cfg) for s in seqs]
    actors = normalise_scenes(seqs, cfg, True, frames)
    origs, thetas = np.array([a.orig for a in actors]), np.array([a.theta for a in actors])
    t.append(time.perf_counter())
    scene, rows, pts, lens = lg._lanes_in_range(m, origs, thetas, cfg, query)
    t.append(time.perf_counter())
    offsets, ctrs, feats, lane_idcs = lg._nodes(pts, lens)
    t.append(time.perf_counter())
    pre_p, suc_p, left_p, right_p = lg._lane_pairs(m, rows, scene)
    t.append(time.perf_counter())
    lg._pre_suc_keys(offsets, lane_idcs, pre_p, suc_p, cfg.num_scales)
    t.append(time.perf_counter())
    lg._left_right(offsets, pre_p, suc_p, left_p, right_p, ctrs, feats, cfg)
    t.append(time.perf_counter())
    graphs = lg.build_lane_graphs(query, origs, thetas, cfg)
    t0 = time.perf_counter()
    d2i_labels(graphs.graph)
    t.append(time.perf_counter())
    graphs.scenes()
    t.append(time.perf_counter())
    out = np.diff(t)
    out[-2] = t[-2] - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timing passes; the best is reported")
    ap.add_argument("--maps", choices=("synth", "grid"), default="synth",
                    help="synth.roads dense cities (if importable) or the test street grid")
    ap.add_argument("--nodes", type=int, nargs=2, default=(0, 10**9), metavar=("MIN", "MAX"),
                    help="keep only scenes with MIN <= lane nodes <= MAX")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    cfg = PreprocessConfig()
    source, maps = dense_maps(rng, args.maps)
    scenes, records = [], []
    for i in range(50 * args.scenes):
        if len(scenes) == args.scenes:
            break
        m = maps[i % len(maps)]
        seq = random_sequence(rng, m, seq_id=i)
        rec = preprocess_scene(seq, m, cfg, True)  # warm-up + sizes
        if args.nodes[0] <= rec.graph.num_nodes <= args.nodes[1]:
            scenes.append((seq, m))
            records.append(rec)
    nodes = np.array([r.graph.num_nodes for r in records])
    lanes = np.array([r.graph.num_lanes for r in records])
    actors = np.array([r.actors.num_actors for r in records])
    print(f"maps: {source}; {len(scenes)} scenes; nodes mean {nodes.mean():.0f} "
          f"(p10 {np.percentile(nodes, 10):.0f}, p90 {np.percentile(nodes, 90):.0f}); "
          f"lanes {lanes.mean():.0f}; actors {actors.mean():.1f}")

    queries = {id(m): MapQuery.of(m) for m in maps}
    chunks = []  # CHUNK scenes of one map at a time, as preprocess_scenes takes them
    for m in maps:
        mine = [s for s, sm in scenes if sm is m]
        chunks += [(mine[i:i + CHUNK], queries[id(m)]) for i in range(0, len(mine), CHUNK)]
    best_phase = np.full(len(PHASES), np.inf)
    best_batch = best_single = np.inf
    for _ in range(args.repeats):
        acc = np.zeros(len(PHASES))
        for seqs, q in chunks:
            acc += phase_times(seqs, q, cfg)
        best_phase = np.minimum(best_phase, acc / len(scenes))
        t0 = time.perf_counter()
        preprocess_scenes([s for s, _ in scenes], [queries[id(m)] for _, m in scenes], cfg, True)
        best_batch = min(best_batch, (time.perf_counter() - t0) / len(scenes))
        t0 = time.perf_counter()
        for s, m in scenes:
            preprocess_scene(s, m, cfg, True)
        best_single = min(best_single, (time.perf_counter() - t0) / len(scenes))
    for name, sec in zip(PHASES, best_phase, strict=True):
        print(f"  {name:<11} {sec * 1e3:7.3f} ms/scene")
    print(f"  {'sum':<11} {best_phase.sum() * 1e3:7.3f} ms/scene")
    print(f"preprocess_scenes total: {best_batch * 1e3:.3f} ms/scene "
          f"({1 / best_batch:.0f} scenes/s/core)")
    print(f"preprocess_scene, scene by scene: {best_single * 1e3:.3f} ms/scene "
          f"({1 / best_single:.0f} scenes/s/core)")


if __name__ == "__main__":
    main()
