"""The server optimiser (FedAvgM / FedAdam, common/server_opt.py): its maths against torch's own
Adam, the first round, pass-through groups, its persisted state, the simulation's rounds and the
server's checkpointed resume, computing the same global model."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import torch

from fmlirl.common.aggregation import aggregate, aggregation_weights
from fmlirl.common.server_opt import ServerOptConfig, ServerOptimizer
from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.irl.config import RunSettings
from fmlirl.irl.federation import build_learners, run_round
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server.coordinator import Coordinator

if TYPE_CHECKING:
    from tests.server.conftest import Grid


def _groups(seed: int) -> dict[str, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return {"reward": {"w": torch.randn(3, 4, generator=g), "n": torch.tensor([7])},
            "critic": {"q": torch.randn(5, generator=g)}}


def test_adam_is_torch_adam_on_the_negative_pseudo_gradient() -> None:
    cfg = ServerOptConfig(kind="adam", lr=0.05, beta1=0.8, beta2=0.9, eps=1e-6)
    opt = ServerOptimizer(cfg)
    model = _groups(0)
    param = torch.nn.Parameter(model["reward"]["w"].clone().double())
    ref = torch.optim.Adam([param], lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.eps)
    for r in range(1, 5):
        agg = _groups(r)
        new = opt.step(agg, model)
        param.grad = -(agg["reward"]["w"].double() - param.detach())
        ref.step()
        assert torch.allclose(new["reward"]["w"].double(), param.detach(), atol=1e-6), r
        assert torch.equal(new["reward"]["n"], agg["reward"]["n"])  # integers pass through
        assert new["critic"] is agg["critic"]  # not in groups: the plain aggregate
        model = new
        param.data = new["reward"]["w"].double().clone()  # the float32 round trip of the model
    assert opt.steps == 4


def test_first_round_and_none_take_the_aggregate() -> None:
    agg = _groups(1)
    opt = ServerOptimizer(ServerOptConfig(kind="adam", lr=0.1))
    assert opt.step(agg, None) is agg and opt.step(agg, {}) is agg and opt.steps == 0
    assert ServerOptimizer().step(agg, _groups(0)) is agg
    # The first step of bias-corrected Adam moves every coordinate by lr toward the aggregate.
    model = _groups(0)
    new = opt.step(agg, model)
    move = new["reward"]["w"] - model["reward"]["w"]
    assert torch.allclose(move.abs(), torch.full_like(move, 0.1), atol=1e-5)
    assert torch.equal(move.sign(), (agg["reward"]["w"] - model["reward"]["w"]).sign())


def test_avgm_accumulates_momentum() -> None:
    opt = ServerOptimizer(ServerOptConfig(kind="avgm", lr=0.5, beta1=0.9))
    model = {"reward": {"w": torch.zeros(2)}}
    agg = {"reward": {"w": torch.tensor([1.0, -2.0])}}
    first = opt.step(agg, model)["reward"]["w"]
    assert torch.allclose(first, torch.tensor([0.5, -1.0]))
    agg2 = {"reward": {"w": first + torch.tensor([1.0, -2.0])}}  # the same delta again
    second = opt.step(agg2, {"reward": {"w": first}})["reward"]["w"]
    assert torch.allclose(second - first, 0.5 * 1.9 * torch.tensor([1.0, -2.0]))


def test_state_round_trips_and_bad_state_is_refused() -> None:
    cfg = ServerOptConfig(kind="adam", lr=0.01)
    a, model = ServerOptimizer(cfg), _groups(0)
    model = a.step(_groups(1), model)
    b = ServerOptimizer(cfg)
    b.load_state_tensors(a.state_tensors())
    nxt = _groups(2)
    assert torch.equal(a.step(nxt, model)["reward"]["w"], b.step(nxt, model)["reward"]["w"])
    bad = a.state_tensors()
    bad["m/reward/w"] = torch.full((3, 4), float("nan"), dtype=torch.float64)
    with pytest.raises(ValueError, match="not usable"):
        ServerOptimizer(cfg).load_state_tensors(bad)
    with pytest.raises(ValueError, match="no tensor"):
        a.step({"reward": {"x": torch.zeros(1)}}, model)


def test_server_opt_needs_an_aggregated_group() -> None:
    with pytest.raises(ValueError, match="server_opt"):
        RunSettings.model_validate({"env": GRID, "aggregate": "q_only",
                                    "server_opt": {"kind": "adam"}})
    with pytest.raises(ValueError, match="server_opt"):
        RunSettings.model_validate({"env": GRID, "server_opt": {"kind": "adam",
                                                               "groups": ["policy"]}})


def test_simulation_round_steps_from_the_global_model(grid: Grid) -> None:
    """Round 1 is the plain mean; round 2's global reward is the optimiser's step from round 1's
    model by the plain aggregate of the clients' updates."""
    settings = RunSettings.model_validate({"env": GRID, "rounds": 2, "local_steps": 1,
                                           "server_opt": {"kind": "adam", "lr": 0.05}})
    shard = load_shard(grid.shard, grid.space)
    learners = build_learners(settings, [shard, shard])
    names = ["reward", "critic"]
    seen: list[list[dict[str, dict[str, torch.Tensor]]]] = []

    def capture(ls: object) -> None:
        seen.append([lr.get_groups(names) for lr in learners])

    opt = ServerOptimizer(settings.server_opt)
    w = aggregation_weights(settings.weighting, [1, 1])
    run_round(learners, settings, None, 1, (), capture, opt)
    first = learners[0].get_groups(names)
    plain1 = aggregate(seen[0], w, names)
    assert all(torch.equal(first[g][n], plain1[g][n]) for g in names for n in first[g])
    run_round(learners, settings, first, 2, (), capture, opt)
    second = learners[0].get_groups(names)
    plain2 = aggregate(seen[1], w, names)
    expect = ServerOptimizer(settings.server_opt).step(plain2, first)  # its first step
    assert torch.equal(second["reward"]["theta"], expect["reward"]["theta"])
    assert torch.equal(second["critic"]["q"], plain2["critic"]["q"])  # not stepped
    assert not torch.equal(second["reward"]["theta"], plain2["reward"]["theta"])


def test_server_steps_like_the_simulation_and_resumes_its_state(tmp_path: Path, grid: Grid) -> None:
    opt_cfg = {"kind": "adam", "lr": 0.05}
    settings = grid.settings(tmp_path, server_opt=opt_cfg)
    c = Coordinator(settings, grid.space)
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, 4, GRID, grid.sp, i).session_id for i in range(2)]
    base = grid.groups()
    mirror = ServerOptimizer(ServerOptConfig.model_validate(opt_cfg))
    model = None
    for r, by in ((1, 0.1), (2, 0.3)):
        updates = [grid.shifted(base, by), grid.shifted(base, 2 * by)]
        c.open_round()
        for i in (1, 0):
            assert grid.push_all(c, sids[i], r, f"n{r}{i}", updates[i]).complete
        c.close_round()
        model = mirror.step(aggregate(updates, [1.0, 1.0], ["reward", "critic"]), model)
        for g, ts in model.items():
            for n, t in ts.items():
                assert torch.equal(c.global_groups[g][n], t), (r, g, n)
    resumed = Coordinator(settings, grid.space)  # from the round-2 checkpoint
    assert resumed.server_opt.steps == mirror.steps == 1
    assert resumed.state.run_id == c.state.run_id and len(c.state.run_id) == 32  # kept over resumes
    for k, t in mirror.state_tensors().items():
        assert torch.equal(resumed.server_opt.state_tensors()[k], t), k
