"""Pretext tasks: targets by hand, masking inside the model, per-scene indexing, registration,
and each head learning its task on a frozen backbone."""

from __future__ import annotations

import math
import typing
from fractions import Fraction

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from ssl_lanes.errors import ConfigError
from ssl_lanes.params import (
    PRETEXT_TASKS,
    D2IParams,
    ManeuverTaskParams,
    MaskParams,
    Params,
    PretextTaskName,
    TrainParams,
    load_params,
)
from ssl_lanes.testing import random_scene
from ssl_lanes.train.batch import SceneBatch, collate
from ssl_lanes.train.model import SSLLanesNet
from ssl_lanes.train.pretext import (
    TASKS,
    CombinedPretext,
    DistanceToIntersection,
    LaneMasking,
    ManeuverClassification,
    PretextTask,
    SuccessClassification,
    UncertaintyWeighting,
    attach_pretext,
    build_pretext,
)
from ssl_lanes.train.pretext.d2i import d2i_class, d2i_regression_target
from ssl_lanes.train.pretext.maneuver import NUM_MANEUVERS, inverse_frequency_weights
from ssl_lanes.train.pretext.masking import group_mask
from ssl_lanes.train.pretext.success import success_targets

INFERENCE_PARAMS = 1_842_601


def _toy_batch(seed: int = 0, num_scenes: int = 4) -> SceneBatch:
    """Random scenes of 3–9 nodes per lane with random d2i hop counts (−1 … 7) and maneuver
    labels (−1 … 5)."""
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng, num_lanes=6, num_actors=5, nodes_per_lane=int(k), extent=30.0)
              for k in rng.integers(3, 10, num_scenes)]
    for scene in scenes:
        scene["d2i"] = rng.integers(-1, 8, scene["node_ctrs"].shape[0])
        scene["maneuver"] = int(rng.integers(-1, NUM_MANEUVERS))
    return collate(scenes)


def _hand_scene(agent: tuple[float, float], end: tuple[float, float],
                nodes: list[tuple[float, float]], last_valid: int = 29) -> dict[str, np.ndarray]:
    """One AGENT at `agent` whose last valid future position (index `last_valid`; −1 = no
    future) is `end`, plus one other actor; lane nodes at `nodes`, one lane, no edges."""
    n = len(nodes)
    ctrs = np.array([agent, (agent[0] + 3.0, agent[1])], np.float32)
    future = np.repeat(ctrs[:, None], 30, 1)
    future[0, max(last_valid, 0):] = 999.0  # invalid steps: garbage that must not be read
    if last_valid >= 0:
        future[0, last_valid] = end
    valid = np.zeros((2, 30), bool)
    valid[0, :last_valid + 1] = True
    valid[1] = True
    feats = np.zeros((2, 20, 3), np.float32)
    feats[..., 2] = 1.0
    empty = np.zeros((0, 2), np.int32)
    scene = {f"{kind}_{s}": empty for s in range(6) for kind in ("pre", "suc")}
    scene.update(
        feats=feats, ctrs=ctrs, future=future, future_valid=valid,
        node_ctrs=np.array(nodes, np.float32).reshape(n, 2),
        node_feats=np.ones((n, 2), np.float32), turn=np.zeros((n, 2), np.float32),
        control=np.zeros(n, bool), intersect=np.zeros(n, bool), left=empty, right=empty,
        lane_idcs=np.zeros(n, np.int64),
    )
    return scene


@pytest.fixture(scope="module")
def model() -> SSLLanesNet:
    torch.manual_seed(0)
    return SSLLanesNet().double().eval()


# ----------------------------------------------------------------------------- registry


def test_registry_is_the_params_list_of_tasks() -> None:
    """One list of tasks: the registry's keys are `PretextTaskName`'s, in order, each class named
    by its key; `pretext` accepts exactly those (and none), alone or as a list."""
    assert tuple(TASKS) == PRETEXT_TASKS == typing.get_args(PretextTaskName)
    assert PRETEXT_TASKS == ("mask", "d2i", "maneuver", "success")
    assert all(cls.name == name for name, cls in TASKS.items())
    hints = typing.get_type_hints(Params)["pretext"]
    assert typing.get_args(typing.get_args(hints)[0]) == ("none", *PRETEXT_TASKS)


def test_build_every_task() -> None:
    params = Params()
    assert build_pretext("none", params, params.model) is None
    for name in TASKS:
        task = build_pretext(name, params, params.model, class_counts=np.ones(NUM_MANEUVERS))
        assert isinstance(task, PretextTask) and task.name == name
    weighted = Params(pretext="maneuver",
                      maneuver=ManeuverTaskParams(class_weights="inverse_frequency"))
    with pytest.raises(ValueError, match="class_counts"):
        build_pretext("maneuver", weighted, weighted.model)
    task = build_pretext("maneuver", weighted, weighted.model,
                         class_counts=np.array([10, 20, 30, 0, 40, 0]))
    assert isinstance(task, ManeuverClassification) and task.class_weight is not None
    cls = build_pretext("d2i", Params(d2i=D2IParams(loss="classification")), params.model)
    assert isinstance(cls, DistanceToIntersection) and cls.head.out_features == 5
    mlp = build_pretext("d2i", Params(d2i=D2IParams(loss="classification", head="mlp")),
                        params.model)
    assert isinstance(mlp, DistanceToIntersection) and mlp.head[-1].out_features == 5
    mask = build_pretext("mask", Params(mask=MaskParams(ratio=0.3, mode="random")), params.model)
    assert isinstance(mask, LaneMasking) and (mask.ratio, mask.mode) == (0.3, "random")


@pytest.mark.parametrize("name", sorted(TASKS))
def test_attach_registers_heads(name: str) -> None:
    params = Params()
    net = SSLLanesNet()
    attach_pretext(net, None)
    assert len(net.pretext_heads) == 0
    task = build_pretext(name, params, params.model, class_counts=np.ones(NUM_MANEUVERS))
    attach_pretext(net, task)
    assert net.pretext_heads[name] is task
    ids = {id(p) for p in net.parameters()}
    assert task is not None and all(id(p) in ids for p in task.parameters())
    head_keys = {f"pretext_heads.{name}.{k}" for k in task.state_dict()}
    assert head_keys and head_keys <= set(net.state_dict())
    exported = net.inference_state_dict()
    assert not head_keys & set(exported)
    assert sum(v.numel() for v in exported.values()) == INFERENCE_PARAMS
    total = sum(p.numel() for p in net.parameters())
    assert total == INFERENCE_PARAMS + sum(p.numel() for p in task.parameters())


# ----------------------------------------------------------------------------- masking


@pytest.mark.parametrize("ratio", [0.3, 0.4, 0.5, 0.57])
def test_group_mask_quota(ratio: float) -> None:
    sizes = [1, 2, 3, 9, 10, 100, 7, 0, 4]
    groups = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    groups = groups[torch.randperm(groups.numel(), generator=torch.Generator().manual_seed(1))]
    gen = torch.Generator().manual_seed(0)
    masks = [group_mask(groups, ratio, gen) for _ in range(3)]
    for mask in masks:
        counts = torch.bincount(groups[mask], minlength=len(sizes)).tolist()
        assert counts == [math.floor(Fraction(str(ratio)) * n) for n in sizes]
    assert not torch.equal(masks[0], masks[1])  # a fresh draw each step
    again = group_mask(groups, ratio, torch.Generator().manual_seed(0))
    assert torch.equal(again, masks[0])


def test_mask_modes_on_a_batch() -> None:
    batch = _toy_batch()
    gen = torch.Generator().manual_seed(0)
    lane = LaneMasking(128, ratio=0.4).node_mask(batch, gen)
    sizes = torch.bincount(batch.node_lane)
    assert torch.equal(torch.bincount(batch.node_lane[lane], minlength=sizes.numel()),
                       torch.floor(0.4 * sizes + 1e-9).long())
    rand = LaneMasking(128, ratio=0.4, mode="random").node_mask(batch, gen)
    per_scene = torch.diff(batch.node_offsets)
    assert torch.equal(torch.bincount(batch.node_scene[rand], minlength=batch.num_scenes),
                       torch.floor(0.4 * per_scene + 1e-9).long())
    batch.node_lane = None
    with pytest.raises(ValueError, match="node_lane"):
        LaneMasking(128).node_mask(batch, gen)


def test_masked_inputs_zeroed_and_targets_original(model: SSLLanesNet) -> None:
    batch = _toy_batch().to("cpu", torch.float64)
    ctrs, feats = batch.node_ctrs.clone(), batch.node_feats.clone()
    task = LaneMasking(128).double()
    mask = task.node_mask(batch, torch.Generator().manual_seed(0))
    assert 0 < int(mask.sum()) < batch.num_nodes
    seen: list[tuple[Tensor, ...]] = []
    hook = model.map_net.register_forward_pre_hook(lambda _m, args: seen.append(args))
    try:
        out = model(batch, mask)
    finally:
        hook.remove()
    seen_ctrs, seen_feats = seen[0][:2]
    assert (seen_ctrs[mask] == 0).all() and (seen_feats[mask] == 0).all()
    assert torch.equal(seen_ctrs[~mask], ctrs[~mask]) and torch.equal(seen_feats[~mask],
                                                                      feats[~mask])
    assert torch.equal(batch.node_ctrs, ctrs) and torch.equal(batch.node_feats, feats)

    got = task.loss(batch, out, mask)
    node = out["node_feat"][mask]
    target_seg, target_ctr = feats[mask], ctrs[mask]  # the original, non-zero values
    assert (target_seg.abs().sum(1) > 0).all()
    seg = F.mse_loss(task.seg(node), target_seg)
    ctr = F.mse_loss(task.ctr(node), target_ctr / 100.0)  # default units: the ±100 m range
    torch.testing.assert_close(got["mask_seg"], seg)
    torch.testing.assert_close(got["mask_ctr"], ctr)
    torch.testing.assert_close(got["pretext"], 0.7 * seg + 0.3 * ctr)
    metres = LaneMasking(128, ctr_units="metres").double()
    metres.load_state_dict(task.state_dict())
    torch.testing.assert_close(metres.loss(batch, out, mask)["mask_ctr"],
                               F.mse_loss(task.ctr(node), target_ctr))
    zero_target = F.mse_loss(task.seg(node), torch.zeros_like(target_seg))
    assert not torch.isclose(got["mask_seg"], zero_target)
    assert int(got["mask_num"]) == int(mask.sum())
    none = task.loss(batch, out, torch.zeros_like(mask))
    assert none["pretext"].item() == 0.0


# ----------------------------------------------------------------------------- d2i


def test_d2i_targets_by_hand() -> None:
    d = torch.tensor([-1, 0, 1, 2, 3, 4, 5, 6, 9])
    torch.testing.assert_close(d2i_regression_target(d, 5), torch.tensor(
        [0, 0, 1, 1 / 2, 1 / 3, 1 / 4, 1 / 5, 0, 0], dtype=torch.float64))
    assert d2i_class(d[d >= 1], 5).tolist() == [0, 1, 2, 3, 4, 4, 4]
    assert d2i_regression_target(d, 2).tolist()[2:5] == [1.0, 0.5, 0.0]


@pytest.mark.parametrize("kind", ["regression", "classification"])
def test_d2i_loss_by_hand(model: SSLLanesNet, kind: str) -> None:
    batch = _toy_batch().to("cpu", torch.float64)
    d = torch.full((batch.num_nodes,), -1)
    d[:5] = torch.tensor([0, 1, 2, 7, -1])
    batch.node_d2i = d
    task = DistanceToIntersection(128, kind).double()
    out = model(batch)
    got = task.loss(batch, out, None)
    pred = task.head(out["node_feat"][1:4])
    if kind == "regression":
        want = F.mse_loss(pred.squeeze(-1), torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64))
    else:
        want = F.cross_entropy(pred, torch.tensor([0, 1, 4]))
        assert 0 <= got["d2i_acc"].item() <= 1
    torch.testing.assert_close(got["pretext"], want)
    assert int(got["d2i_num"]) == 3
    batch.node_d2i = torch.zeros(batch.num_nodes, dtype=torch.long)  # all intersection
    assert task.loss(batch, out, None)["pretext"].item() == 0.0
    batch.node_d2i = None
    with pytest.raises(ValueError, match="node_d2i"):
        task.loss(batch, out, None)


# ----------------------------------------------------------------------------- maneuver


def test_maneuver_loss_by_hand(model: SSLLanesNet) -> None:
    batch = _toy_batch().to("cpu", torch.float64)
    batch.maneuver = torch.tensor([2, -1, 5, 0])
    out = model(batch)
    counts = np.array([10, 20, 30, 0, 40, 0])
    weight = inverse_frequency_weights(counts)
    torch.testing.assert_close(weight, torch.tensor([2.5, 1.25, 5 / 6, 0.0, 0.625, 0.0]))
    for task in (ManeuverClassification(128), ManeuverClassification(128, weight)):
        task.double()
        got = task.loss(batch, out, None)
        agents = batch.agent_index[[0, 2, 3]]
        logits = task.head(out["actor_feat"][agents])
        labels = torch.tensor([2, 5, 0])
        w = None if task.class_weight is None else task.class_weight.double()
        torch.testing.assert_close(got["pretext"], F.cross_entropy(logits, labels, weight=w))
        assert int(got["maneuver_num"]) == 3
    batch.maneuver = torch.full((4,), -1)
    assert task.loss(batch, out, None)["pretext"].item() == 0.0
    batch.maneuver = None
    with pytest.raises(ValueError, match="maneuver"):
        task.loss(batch, out, None)
    with pytest.raises(ValueError):
        inverse_frequency_weights(np.ones(5))


# ----------------------------------------------------------------------------- success


def test_success_candidates_per_scene() -> None:
    """Every scene's AGENT is at its own origin; a node of another scene is within the radius
    of this scene's AGENT, and scene 2's AGENT is far from its first node: candidates must come
    from each node's own scene, at global offsets (the reference used scene 0's nodes)."""
    scenes = [
        _hand_scene((0, 0), (10.5, 0), [(10, 0), (40, 0), (0, 25)]),
        _hand_scene((0, 0), (0, -28), [(100, 0), (5, 5), (50, 50), (0, -29)], last_valid=14),
        _hand_scene((200, 0), (205, 2), [(0, 0), (190, 0), (205, 3)]),
    ]
    for positives in ("anywhere", "radius"):  # no node beyond the radius is near a goal here
        cand, target = success_targets(collate(scenes), 30.0, 2.0, positives)
        assert cand.tolist() == [0, 2, 4, 6, 8, 9]
        assert target.tolist() == [1, 0, 0, 1, 0, 1]

    rng = np.random.default_rng(3)
    random = [random_scene(rng, num_lanes=int(k), num_actors=3, extent=40.0)
              for k in (5, 0, 9, 3)]
    batch = collate(random)
    for positives in ("anywhere", "radius"):
        cand, target = success_targets(batch, 30.0, 2.0, positives)
        want_cand, want_target = [], []
        for s, scene in enumerate(random):  # per-scene loop, local → global indices
            valid = np.flatnonzero(scene["future_valid"][0])
            if valid.size == 0:
                continue
            end = scene["future"][0, valid[-1]]
            near = np.linalg.norm(scene["node_ctrs"] - scene["ctrs"][0], axis=1) <= 30.0
            goal = np.linalg.norm(scene["node_ctrs"] - end, axis=1) <= 2.0
            local = np.flatnonzero(near | goal if positives == "anywhere" else near)
            want_cand += (local + int(batch.node_offsets[s])).tolist()
            want_target += goal[local].tolist()
        assert cand.tolist() == want_cand and target.tolist() == want_target


def test_success_goal_beyond_the_radius_is_a_positive() -> None:
    """A fast AGENT ends 45 m away: its goal nodes lie outside the 30 m disc and are still its
    positives (the reference's rule); `positives="radius"` drops them, leaving none."""
    batch = collate([_hand_scene((0, 0), (45, 0), [(10, 0), (44.5, 0), (46, 1), (80, 0)])])
    cand, target = success_targets(batch, 30.0, 2.0)
    assert cand.tolist() == [0, 1, 2] and target.tolist() == [0, 1, 1]
    cand, target = success_targets(batch, 30.0, 2.0, "radius")
    assert cand.tolist() == [0] and target.tolist() == [0]


@pytest.mark.parametrize(("name", "linear", "mlp"), [
    ("mask", 2 * (128 * 2 + 2), 2 * (128 * 2 + 2 + 2 * 128 * 128 + 4 * 128)),
    ("d2i", 128 + 1, 128 + 1 + 2 * 128 * 128 + 4 * 128),
    ("maneuver", 6 * 129, 6 * 129 + 2 * 128 * 128 + 4 * 128),
])
def test_heads_are_the_papers_linear_map_or_an_mlp(name: str, linear: int, mlp: int) -> None:
    """linear: Θ_ss is one linear map (weights + bias); mlp adds a LinearRes (two bias-free
    128 × 128 linears, each with a GroupNorm of 2 × 128 parameters)."""
    def count(head: str) -> int:
        params = Params(mask=MaskParams(head=head), d2i=D2IParams(head=head),
                        maneuver=ManeuverTaskParams(head=head))
        task = build_pretext(name, params, params.model, class_counts=np.ones(NUM_MANEUVERS))
        return sum(p.numel() for p in task.parameters())
    assert (count("linear"), count("mlp")) == (linear, mlp)


def test_success_focal_by_hand(model: SSLLanesNet) -> None:
    batch = collate([_hand_scene((0, 0), (5.5, 0), [(1, 0), (5, 0), (10, 0)])])
    batch = batch.to("cpu", torch.float64)
    task = SuccessClassification(128, 128).double()
    out = model(batch)
    cand, target = success_targets(batch, task.radius, task.epsilon)
    assert cand.tolist() == [0, 1, 2] and target.tolist() == [0, 1, 0]
    z = task.logits(batch, out, cand)
    p = torch.sigmoid(z)
    want = (-(1 - p[1]) ** 2 * torch.log(p[1])
            - p[0] ** 2 * torch.log(1 - p[0]) - p[2] ** 2 * torch.log(1 - p[2])) / 1
    got = task.loss(batch, out, None)
    torch.testing.assert_close(got["pretext"], want)
    assert int(got["success_num_pos"]) == 1 and int(got["success_num_cand"]) == 3
    # negatives are pushed towards failure, the positive towards success
    leaf = z.detach().requires_grad_()
    p = torch.sigmoid(leaf)
    loss = (-(1 - p[1]) ** 2 * torch.log(p[1])
            - p[0] ** 2 * torch.log(1 - p[0]) - p[2] ** 2 * torch.log(1 - p[2]))
    loss.backward()
    assert leaf.grad[0] > 0 and leaf.grad[2] > 0 and leaf.grad[1] < 0


def test_success_without_positive_or_future(model: SSLLanesNet) -> None:
    task = SuccessClassification(128, 128).double()
    no_pos = collate([_hand_scene((0, 0), (80, 0), [(1, 0), (5, 0)])]).to("cpu", torch.float64)
    out = model(no_pos)
    got = task.loss(no_pos, out, None)
    z = task.logits(no_pos, out, torch.tensor([0, 1]))
    p = torch.sigmoid(z)
    torch.testing.assert_close(got["pretext"], -(p**2 * torch.log(1 - p)).sum())
    no_future = collate([_hand_scene((0, 0), (0, 0), [(1, 0), (5, 0)], last_valid=-1)])
    no_future = no_future.to("cpu", torch.float64)
    out = model(no_future)
    got = task.loss(no_future, out, None)
    assert got["pretext"].item() == 0.0 and int(got["success_num_cand"]) == 0
    got["pretext"].backward()  # an empty selection still backpropagates (zero gradients)


def test_success_logits_batch_independent(model: SSLLanesNet) -> None:
    rng = np.random.default_rng(5)
    scenes = [random_scene(rng, num_lanes=k, num_actors=4, extent=30.0) for k in (6, 3, 8)]
    task = SuccessClassification(128, 128).double()
    together = collate(scenes).to("cpu", torch.float64)
    cand, _ = success_targets(together, task.radius, task.epsilon)
    logits = task.logits(together, model(together), cand)
    parts = []
    for scene in scenes:
        alone = collate([scene]).to("cpu", torch.float64)
        c, _ = success_targets(alone, task.radius, task.epsilon)
        parts.append(task.logits(alone, model(alone), c))
    torch.testing.assert_close(logits, torch.cat(parts), rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------- learning


@pytest.mark.parametrize("params", [
    Params(pretext="mask"),
    Params(pretext="mask", mask=MaskParams(mode="random")),
    Params(pretext="d2i"),
    Params(pretext="d2i", d2i=D2IParams(loss="classification")),
    Params(pretext="maneuver", maneuver=ManeuverTaskParams(class_weights="inverse_frequency")),
    # ~18 s on 2 cores (the others ~2.5 s)
    pytest.param(Params(pretext="success"), marks=pytest.mark.slow),
], ids=["mask", "mask-random", "d2i", "d2i-cls", "maneuver", "success"])
def test_head_learns_on_frozen_backbone(params: Params) -> None:
    torch.manual_seed(0)
    net = SSLLanesNet().eval()
    task = build_pretext(params.pretext, params, params.model,
                         class_counts=np.array([5, 4, 3, 2, 2, 1]))
    assert task is not None
    attach_pretext(net, task)
    batch = _toy_batch(seed=1, num_scenes=8)
    mask = task.node_mask(batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = net(batch, mask)
    optimizer = torch.optim.Adam(task.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = task.loss(batch, out, mask)["pretext"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(math.isfinite(x) for x in losses)
    assert min(losses[-5:]) < 0.7 * losses[0], losses[::10]


# ----------------------------------------------------------------------------- combined tasks


def _combined_batch() -> SceneBatch:
    batch = _toy_batch(seed=2).to("cpu", torch.float64)
    batch.node_d2i = torch.arange(batch.num_nodes) % 7 - 1
    batch.maneuver = torch.tensor([0, 3, -1, 5])
    return batch


def test_combined_tasks_are_each_tasks_own_loss(model: SSLLanesNet) -> None:
    """One forward with the union of the masks; each term equals that task's loss alone."""
    params = Params(pretext=("mask", "d2i", "maneuver", "success"))
    combined = build_pretext(params.pretext_tasks, params, params.model,
                             class_counts=np.ones(NUM_MANEUVERS)).double()
    assert isinstance(combined, CombinedPretext) and combined.name == "mask+d2i+maneuver+success"
    singles = {t.name: t for t in combined.tasks}
    assert sum(p.numel() for p in combined.parameters()) == sum(
        p.numel() for t in singles.values() for p in t.parameters())
    batch = _combined_batch()
    mask = combined.node_mask(batch, torch.Generator().manual_seed(4))
    assert torch.equal(mask, singles["mask"].node_mask(batch, torch.Generator().manual_seed(4)))
    out = model(batch, mask)
    terms, diagnostics = combined.loss_terms(batch, out, mask)
    assert list(terms) == ["mask", "d2i", "maneuver", "success"]
    for name, task in singles.items():
        torch.testing.assert_close(terms[name], task.loss(batch, out, mask)["pretext"])
    assert {"mask_seg", "d2i_num", "maneuver_acc", "success_num_pos"} <= set(diagnostics)
    total = combined.loss(batch, out, mask)["pretext"]
    torch.testing.assert_close(total, sum(terms.values()))
    with pytest.raises(ValueError):
        CombinedPretext([singles["mask"]])


def test_uncertainty_weighting_by_hand() -> None:
    weights = UncertaintyWeighting(["prediction", "mask", "success"])
    with torch.no_grad():
        weights.log_vars.copy_(torch.tensor([0.0, 1.5, -0.5]))
    losses = {"prediction": torch.tensor(2.0), "mask": torch.tensor(30.0),
              "success": torch.tensor(0.25)}
    total, logs = weights(losses)
    want = 2.0 + (math.exp(-1.5) * 30.0 + 1.5) + (math.exp(0.5) * 0.25 - 0.5)
    assert total.item() == pytest.approx(want)
    assert logs["log_var_mask"].item() == 1.5 and not logs["log_var_mask"].requires_grad
    total.backward()  # d/ds (e^{-s} L + s) = 1 − e^{-s} L
    torch.testing.assert_close(weights.log_vars.grad, torch.tensor(
        [1 - 2.0, 1 - math.exp(-1.5) * 30.0, 1 - math.exp(0.5) * 0.25]))


@pytest.mark.parametrize("weighting", ["fixed", "uncertainty"])
def test_train_step_weights_combined_losses(weighting: str) -> None:
    """Gradients reach every head and, with learned weights, every log-variance; the weighted
    total is what the trainer backpropagates."""
    from ssl_lanes.train.trainer import train_step_losses

    torch.manual_seed(0)
    params = Params(pretext=("mask", "success"),
                    train=TrainParams(pretext_weighting=weighting, pretext_weight=0.5))
    net = SSLLanesNet().double()
    attach_pretext(net, build_pretext(params.pretext_tasks, params, params.model))
    if weighting == "uncertainty":
        attach_pretext(net, UncertaintyWeighting(["prediction", "mask", "success"]))
    batch = _combined_batch()
    losses = train_step_losses(net, net.pretext_heads["mask+success"], batch, params,
                               torch.Generator().manual_seed(1))
    pred, mask, success = (losses[k] for k in ("total", "pretext_mask", "pretext_success"))
    if weighting == "fixed":
        torch.testing.assert_close(losses["loss"], pred + 0.5 * (mask + success))
    else:  # log-variances start at 0: every weight is 1
        torch.testing.assert_close(losses["loss"], pred + mask.double() + success.double())
        assert {"log_var_prediction", "log_var_mask", "log_var_success"} <= set(losses)
    losses["loss"].backward()
    for name, head in net.pretext_heads.items():
        for p_name, p in head.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, (name, p_name)


def test_pretext_list_from_params_yaml(tmp_path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("pretext: [mask, success]\ntrain:\n  pretext_weighting: uncertainty\n")
    params = load_params(path)
    assert params.pretext_tasks == ("mask", "success") and params.pretext_name == "mask+success"
    path.write_text("pretext: d2i\n")
    assert load_params(path).pretext_tasks == ("d2i",)
    for bad in ("[mask, mask]", "[none]", "[]", "[jigsaw]", "jigsaw"):
        path.write_text(f"pretext: {bad}\n")
        with pytest.raises(ConfigError, match="pretext"):
            load_params(path)


def test_a_horizon_unlike_the_shards_is_a_config_error() -> None:
    from ssl_lanes.params import ModelParams
    from ssl_lanes.train.trainer import train_step_losses

    params = Params(model=ModelParams(num_preds=60))
    net = SSLLanesNet(params.model).double()
    with pytest.raises(ConfigError, match="num_preds is 60 but the shards hold 30"):
        train_step_losses(net, None, _toy_batch().to("cpu", torch.float64), params,
                          torch.Generator().manual_seed(0))
