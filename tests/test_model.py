"""SSLLanesNet: parameter counts, batching, equality with a LaneGCN-style loop implementation
(`ssl_lanes.testing.reference_forward`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ssl_lanes.testing import random_scene, reference_forward, reference_pairs
from ssl_lanes.train.batch import collate
from ssl_lanes.train.layers import pair_index
from ssl_lanes.train.model import SSLLanesNet


def _scenes(seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Scene 0 ordinary; scene 1 one actor far from every lane (no M2A pair); scene 2 three
    actors close together but with no lane node within 12 m (A2A pairs only); scene 3 no lane
    node at all."""
    rng = np.random.default_rng(seed)
    ordinary = random_scene(rng, num_lanes=10, num_actors=5, extent=30.0)
    lonely = random_scene(rng, num_lanes=4, num_actors=1, extent=30.0)
    lonely["ctrs"] = np.array([[400.0, -300.0]], np.float32)
    offmap = random_scene(rng, num_lanes=5, num_actors=3, extent=30.0)
    offmap["ctrs"] = np.array([[80.0, 80.0], [85.0, 78.0], [70.0, 90.0]], np.float32)
    mapless = random_scene(rng, num_lanes=0, num_actors=2)
    return [ordinary, lonely, offmap, mapless]


@pytest.fixture(scope="module")
def model() -> SSLLanesNet:
    torch.manual_seed(0)
    net = SSLLanesNet().double()
    for p in net.parameters():  # non-trivial norm affines, so their gradients are tested too
        if p.dim() == 1:
            p.data.add_(0.1 * torch.randn_like(p))
    return net


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts() -> None:
    net = SSLLanesNet()
    assert _count(net) == 1_842_601
    assert _count(net.actor_net) == 422_720
    assert _count(net.map_net) == 559_360
    assert [_count(a) for a in [*net.m2a.att, *net.a2a.att]] == [132_736] * 4
    net.pretext_heads["probe"] = nn.Linear(128, 3)
    exported = net.inference_state_dict()
    assert sum(v.numel() for v in exported.values()) == 1_842_601
    assert not any(k.startswith("pretext_heads") for k in exported)


def test_pairs_match_loops() -> None:
    gen = torch.Generator().manual_seed(1)
    tgt_counts, ctx_counts = [3, 0, 5, 1], [4, 6, 0, 2]
    tgt = [torch.rand(n, 2, generator=gen) * 20 for n in tgt_counts]
    ctx = [torch.rand(n, 2, generator=gen) * 20 for n in ctx_counts]
    scene = [torch.full((n,), s) for s, n in enumerate(tgt_counts)]
    cscene = [torch.full((n,), s) for s, n in enumerate(ctx_counts)]
    fast = pair_index(torch.cat(tgt), torch.cat(scene), torch.cat(ctx), torch.cat(cscene), 4, 9.0)
    ref = reference_pairs(tgt, ctx, 9.0)
    assert all(torch.equal(f, r) for f, r in zip(fast, ref, strict=True))
    assert 0 < fast[0].numel() < sum(a * b for a, b in zip(tgt_counts, ctx_counts, strict=True))
    # contexts in any scene order, several target chunks: same set of pairs
    perm = torch.randperm(sum(ctx_counts), generator=gen)
    hi, wi = pair_index(torch.cat(tgt), torch.cat(scene), torch.cat(ctx)[perm],
                        torch.cat(cscene)[perm], 4, 9.0, max_block=7)
    got = sorted(zip(hi.tolist(), perm[wi].tolist(), strict=True))
    assert got == sorted(zip(*(t.tolist() for t in ref), strict=True))
    none = pair_index(torch.cat(tgt), torch.cat(scene), torch.zeros(0, 2),
                      torch.zeros(0, dtype=torch.long), 4, 9.0)
    assert none[0].numel() == none[1].numel() == 0


def test_zero_pair_scenes_are_exercised(model: SSLLanesNet) -> None:
    batch = collate(_scenes())
    hi, _ = pair_index(batch.actor_ctrs, batch.actor_scene, batch.node_ctrs, batch.node_scene,
                       batch.num_scenes, model.config.m2a_dist)
    assert set(batch.actor_scene[hi].tolist()) == {0}


def test_matches_reference_and_gradients(model: SSLLanesNet) -> None:
    batch = collate(_scenes()).to("cpu", torch.float64)
    gen = torch.Generator().manual_seed(0)
    fast, ref = model(batch), reference_forward(model, batch)
    weights = {k: torch.randn(v.shape, dtype=torch.float64, generator=gen) for k, v in fast.items()}
    for k in weights:
        torch.testing.assert_close(fast[k], ref[k], rtol=1e-10, atol=1e-10, msg=k)
    grads = []
    for out in (fast, ref):  # the same weighted sum of each implementation's outputs
        model.zero_grad()
        sum((out[k] * w).sum() for k, w in weights.items()).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()
                      if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    assert len(grads[0]) == len(list(model.parameters()))  # every parameter gets a gradient
    for name, grad in grads[0].items():
        torch.testing.assert_close(grad, grads[1][name], rtol=1e-9, atol=1e-10, msg=name)


def test_batch_independence(model: SSLLanesNet) -> None:
    scenes = _scenes(seed=3)
    together = model(collate(scenes).to("cpu", torch.float64))
    actor_off = np.cumsum([0] + [s["ctrs"].shape[0] for s in scenes])
    node_off = np.cumsum([0] + [s["node_ctrs"].shape[0] for s in scenes])
    for s, scene in enumerate(scenes):
        alone = model(collate([scene]).to("cpu", torch.float64))
        for key, off in (("reg", actor_off), ("cls", actor_off), ("actor_feat", actor_off),
                         ("node_feat", node_off)):
            torch.testing.assert_close(together[key][off[s]:off[s + 1]], alone[key],
                                       rtol=0, atol=1e-5)


def test_outputs_and_gradient_flow() -> None:
    torch.manual_seed(0)
    net = SSLLanesNet()
    batch = collate(_scenes(seed=5))
    out = net(batch)
    a, n = batch.num_actors, batch.num_nodes
    assert out["reg"].shape == (a, 6, 30, 2) and out["cls"].shape == (a, 6)
    assert out["actor_feat"].shape == (a, 128) and out["node_feat"].shape == (n, 128)
    assert bool((out["cls"][:, :-1] >= out["cls"][:, 1:]).all())
    (out["reg"].sum() + out["cls"].sum()).backward()
    edges = {**{f"pre{s}": e for s, e in enumerate(batch.pre)},
             **{f"suc{s}": e for s, e in enumerate(batch.suc)},
             "left": batch.left, "right": batch.right}
    unused = {f"map_net.fuse.{k}.{i}.weight" for k, e in edges.items() if len(e) == 0
              for i in range(2)}
    dead = [name for name, p in net.named_parameters()
            if name not in unused and (p.grad is None or not bool(p.grad.abs().sum() > 0))]
    assert dead == []


def test_node_mask_zeroes_map_inputs(model: SSLLanesNet) -> None:
    batch = collate(_scenes()).to("cpu", torch.float64)
    mask = torch.zeros(batch.num_nodes, dtype=torch.bool)
    torch.testing.assert_close(model(batch, mask)["reg"], model(batch)["reg"])
    mask[::3] = True
    out = model(batch, mask)
    op = model.map_net.relation_operator(batch, torch.float64)
    zeroed = model.map_net(batch.node_ctrs * ~mask[:, None], batch.node_feats * ~mask[:, None], *op)
    torch.testing.assert_close(out["node_feat"], zeroed)
    assert not torch.allclose(out["node_feat"], model(batch)["node_feat"])


def test_collate_offsets_and_to() -> None:
    scenes = _scenes()
    batch = collate(scenes)
    n0, n1 = (s["node_ctrs"].shape[0] for s in scenes[:2])
    e = scenes[1]["suc_1"].shape[0]
    start = scenes[0]["suc_1"].shape[0]
    assert torch.equal(batch.suc[1][start:start + e],
                       torch.from_numpy(scenes[1]["suc_1"].astype(np.int64)) + n0)
    assert batch.actor_feats.shape == (11, 3, 20) and batch.actor_feats.is_contiguous()
    assert torch.equal(batch.actor_feats[5], torch.from_numpy(scenes[1]["feats"][0].T))
    assert batch.agent_index.tolist() == [0, 5, 6, 9]
    n2 = scenes[2]["node_ctrs"].shape[0]
    assert batch.node_scene.tolist() == [0] * n0 + [1] * n1 + [2] * n2
    assert batch.node_offsets.tolist() == [0, n0, n0 + n1, n0 + n1 + n2, n0 + n1 + n2]
    assert batch.node_lane is not None and int(batch.node_lane[n0]) == 10
    moved = batch.to("cpu", torch.float64)
    assert moved.node_ctrs.dtype == torch.float64 and moved.left.dtype == torch.int64
    assert moved.actor_future_valid is not None and moved.actor_future_valid.dtype == torch.bool
    with pytest.raises(ValueError, match="future"):
        collate([scenes[0], {k: v for k, v in scenes[1].items() if not k.startswith("future")}])


def test_mixed_precision_forward_backward() -> None:
    """Under bfloat16 autocast (the `train.amp` path) the model runs, stays close to float32,
    and every parameter gets a finite gradient."""
    torch.manual_seed(0)
    rng = np.random.default_rng(5)
    batch = collate([random_scene(rng) for _ in range(3)])
    net = SSLLanesNet()
    ref = net(batch)["reg"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch)
    err = (out["reg"].float() - ref).abs().mean()  # mean: near-tied modes may swap order
    assert err < 0.01 * ref.abs().mean()
    (out["reg"].float().abs().mean() + out["cls"].float().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
