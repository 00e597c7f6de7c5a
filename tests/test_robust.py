"""Robust aggregation (median, trimmed mean, update clipping) and a poisoned client.

Unit tests of every rule against hand-computed values, independence of the arrival order, the
same bits from ``aggregate`` (simulation) and the server's Coordinator, the config, and the
5-client finite-MDP experiment: one poisoned client breaks the plain mean, the median holds.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import pytest
import torch
from pydantic import ValidationError

from fmlirl.common.aggregation import (
    GroupAggregator,
    RobustConfig,
    aggregate,
    aggregation_weights,
    clip_updates,
    trim_count,
    weighted_mean,
)
from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.irl.attacks import AttackConfig, poison_group
from fmlirl.server.coordinator import Coordinator, RefusedError
from fmlirl.server.settings import ServerSettings, run_identity
from tests.test_network_faults import GRID, SP, SPACE, grid_groups, push_all, settings, shifted


def vec(*xs: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.tensor(xs, dtype=dtype)


def combine(rule: str, groups: list[dict[str, torch.Tensor]], weights: list[float] | None = None,
            reference: dict[str, torch.Tensor] | None = None, **kw: Any) -> dict[str, torch.Tensor]:
    robust = RobustConfig(reward=rule, **kw)
    out = aggregate([{"reward": g} for g in groups], weights or [1.0] * len(groups), ["reward"],
                    robust, None if reference is None else {"reward": reference})
    return out["reward"]


# ---------------------------------------------------------------------------------------------
# The rules, by hand.

def test_median_odd_and_even() -> None:
    g = [{"w": vec(1, 50)}, {"w": vec(5, -3)}, {"w": vec(2, 7)}]
    torch.testing.assert_close(combine("median", g)["w"], vec(2, 7), rtol=0, atol=0)
    g.append({"w": vec(4, 8)})  # even count: the mean of the middle two
    torch.testing.assert_close(combine("median", g)["w"], vec(3, 7.5), rtol=0, atol=0)


def test_median_and_trimmed_mean_ignore_weights() -> None:
    g = [{"w": vec(0.0)}, {"w": vec(1.0)}, {"w": vec(10.0)}]
    assert float(combine("median", g, [1, 1, 100])["w"]) == 1.0
    assert float(combine("trimmed_mean", g, [1, 1, 100], trim_fraction=0.4)["w"]) == 1.0
    assert float(combine("mean", g, [1, 1, 98])["w"]) == pytest.approx(9.81)


def test_trimmed_mean_drops_floor_fraction_at_each_end() -> None:
    g = [{"w": vec(x, -x)} for x in (0.0, 1.0, 2.0, 3.0, 100.0)]
    # N = 5, fraction 0.2: one dropped at each end, the mean of the middle three.
    torch.testing.assert_close(combine("trimmed_mean", g)["w"], vec(2, -2), rtol=0, atol=0)
    # fraction 0.1: floor(0.5) = 0 dropped, the plain (unweighted) mean.
    torch.testing.assert_close(combine("trimmed_mean", g, trim_fraction=0.1)["w"], vec(21.2, -21.2))
    assert [trim_count(n, 0.2) for n in (1, 4, 5, 9, 10)] == [0, 0, 1, 1, 2]
    for n in range(1, 30):
        for f in (0.0, 0.1, 0.25, 0.33, 0.49):
            assert n - 2 * trim_count(n, f) >= 1


def test_clip_norm_over_all_float_tensors_of_a_group() -> None:
    ref = {"a": vec(1.0), "b": vec(0.0, 0.0)}
    ups = [{"a": vec(4.0), "b": vec(4.0, 0.0)},   # delta (3, 4, 0), norm 5
           {"a": vec(1.0), "b": vec(0.0, 1.0)}]   # delta (0, 0, 1), norm 1
    clipped, norms = clip_updates(ups, ref, clip_norm=2.5, clip_factor=0.0)
    assert norms == [5.0, 1.0]
    torch.testing.assert_close(clipped[0]["a"], vec(2.5))          # 1 + 3/2
    torch.testing.assert_close(clipped[0]["b"], vec(2.0, 0.0))     # 0 + 4/2
    torch.testing.assert_close(clipped[1]["b"], vec(0.0, 1.0))     # under the limit: unchanged


def test_adaptive_clip_and_mean_keeps_weights() -> None:
    ref = {"w": vec(0.0, 0.0)}
    ups = [{"w": vec(1.0, 0.0)}, {"w": vec(0.0, 2.0)}, {"w": vec(10.0, 0.0)}]
    # Norms 1, 2, 10: median 2, factor 1.5 -> tau 3; the third becomes (3, 0).
    out = combine("mean", ups, [1, 2, 1], reference=ref, clip_factor=1.5)
    torch.testing.assert_close(out["w"], vec((1 + 3) / 4, 4 / 4))
    # Both limits: the smaller one (clip_norm 1.5) wins.
    out = combine("mean", ups, [1, 1, 1], reference=ref, clip_factor=1.5, clip_norm=1.5)
    torch.testing.assert_close(out["w"], vec((1 + 1.5) / 3, 1.5 / 3))


def test_round_one_reference_is_the_coordinate_median() -> None:
    ups = [{"w": vec(0.0)}, {"w": vec(1.0)}, {"w": vec(10.0)}]
    # No previous global model: reference = median 1; deltas -1, 0, 9, median norm 1;
    # factor 2 -> tau 2: the last update becomes 1 + 2 = 3, the mean (0 + 1 + 3) / 3.
    out = combine("mean", ups, clip_factor=2.0)
    torch.testing.assert_close(out["w"], vec(4 / 3))
    # With a previous global model of 0 instead: norms 0, 1, 10, median 1, tau 2 -> (0 + 1 + 2) / 3.
    out = combine("mean", ups, reference={"w": vec(0.0)}, clip_factor=2.0)
    torch.testing.assert_close(out["w"], vec(1.0))


def test_integer_tensors_pass_through_and_must_agree() -> None:
    g = [{"w": vec(float(i), dtype=torch.float32), "n": torch.tensor(7),
          "mask": torch.tensor([True, False])} for i in range(3)]
    for rule in ("median", "trimmed_mean", "mean"):
        out = combine(rule, g, clip_norm=0.5)
        assert out["w"].dtype == torch.float32 and out["n"].dtype == torch.int64
        assert int(out["n"]) == 7 and out["mask"].tolist() == [True, False]
    bad = [*g[:2], {**g[2], "n": torch.tensor(8)}]
    with pytest.raises(ValueError, match=r"client 2.*'n' differs"):
        combine("median", bad)


def test_default_is_the_streaming_mean_bit_for_bit() -> None:
    gen = torch.Generator().manual_seed(1)
    groups = [{"w": torch.randn(1000, generator=gen), "v": torch.randn(3, 4, generator=gen)}
              for _ in range(4)]
    w = aggregation_weights("demos", [3, 1, 7, 2])
    out = aggregate([{"reward": g} for g in groups], w, ["reward"], RobustConfig())["reward"]
    ref = weighted_mean(groups, w)
    assert all(torch.equal(out[k], ref[k]) for k in ref)
    acc = GroupAggregator("reward", RobustConfig(critic="median"))  # another group's rule
    assert not acc.buffered


@pytest.mark.parametrize("robust", [
    RobustConfig(reward="median"), RobustConfig(reward="trimmed_mean"),
    RobustConfig(reward="median", clip_factor=1.0), RobustConfig(reward="trimmed_mean", clip_norm=3.0),
    RobustConfig(reward="mean", clip_factor=1.5)], ids=["median", "trimmed", "median+clipf",
                                                        "trimmed+clipn", "mean+clipf"])
@pytest.mark.parametrize("with_reference", [False, True])
def test_robust_rules_do_not_depend_on_arrival_order(robust: RobustConfig,
                                                     with_reference: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    groups = [{"a": torch.randn(300, generator=gen) * 10 ** (i - 2),
               "b": torch.randn(7, 3, generator=gen, dtype=torch.float64) * (i + 1),
               "n": torch.tensor([1, 2])} for i in range(5)]
    reference = ({"a": torch.zeros(300), "b": torch.ones(7, 3, dtype=torch.float64),
                  "n": torch.tensor([1, 2])} if with_reference else None)
    w = aggregation_weights("demos", [3, 1, 7, 2, 5])

    def run(order: tuple[int, ...]) -> dict[str, torch.Tensor]:
        acc = GroupAggregator("reward", robust, reference)
        for i in order:
            acc.add(groups[i], w[i])
        return acc.result()

    first = run(tuple(range(5)))
    for perm in itertools.permutations(range(5)):
        out = run(perm)
        assert all(torch.equal(out[k], first[k]) for k in first), perm


# ---------------------------------------------------------------------------------------------
# Config.

def test_config_validation() -> None:
    with pytest.raises(ValidationError, match="'mean', 'median' or 'trimmed_mean'"):
        RobustConfig(reward="mode")
    for bad in ({"trim_fraction": 0.5}, {"trim_fraction": -0.1}, {"clip_norm": -1.0},
                {"clip_factor": -2.0}, {"critics": "median"}):
        with pytest.raises(ValidationError):
            RobustConfig.model_validate(bad)
    assert RobustConfig(critic="median").rule("critic") == "median"
    assert RobustConfig(critic="median").rule("reward") == "mean"


def test_config_from_flags_toml_and_env(tmp_path: Path) -> None:
    from fmlirl.cli.main import SimulateSettings, build_parser
    from fmlirl.common.config import ConfigError, load_settings

    args = build_parser().parse_args(["simulate", "--robust.reward", "median", "--robust.clip-factor",
                                      "2", "--attack.kind", "sign_flip", "--attack.clients", "0",
                                      "--attack.strength", "4"])
    s = load_settings(SimulateSettings, args)
    assert s.robust == RobustConfig(reward="median", clip_factor=2.0)
    assert s.attack == AttackConfig(kind="sign_flip", clients=(0,), strength=4.0)
    with pytest.raises(SystemExit):  # argparse: invalid choice
        build_parser().parse_args(["simulate", "--robust.critic", "mode"])
    toml = tmp_path / "run.toml"
    toml.write_text('[robust]\ncritic = "trimmed_mean"\ntrim_fraction = 0.25\n')
    server = load_settings(ServerSettings, None, toml, environ={"FMLIRL_ROBUST__REWARD": "median"})
    assert server.robust == RobustConfig(reward="median", critic="trimmed_mean", trim_fraction=0.25)
    with pytest.raises(ConfigError, match=r"robust\.actor.*Input should be 'mean', 'median'"):
        load_settings(ServerSettings, None, None, environ={"FMLIRL_ROBUST__ACTOR": "avg"})


def test_resumed_run_cannot_switch_rules(tmp_path: Path) -> None:
    a = ServerSettings.model_validate({"run_dir": str(tmp_path)})
    b = ServerSettings.model_validate({"run_dir": str(tmp_path), "robust": {"reward": "median"}})
    assert run_identity(a) != run_identity(b)
    c = Coordinator(settings(tmp_path), SPACE)
    c._checkpoint()
    with pytest.raises(ValueError, match="robust"):
        Coordinator(settings(tmp_path, robust={"critic": "median"}), SPACE)


# ---------------------------------------------------------------------------------------------
# The server computes what the simulation computes.

ROBUST = {"reward": "median", "critic": "trimmed_mean", "trim_fraction": 0.34, "clip_factor": 2.0}


def test_server_matches_aggregate_and_a_poisoned_update_is_outvoted(tmp_path: Path) -> None:
    robust = RobustConfig.model_validate(ROBUST)
    c = Coordinator(settings(tmp_path, robust=ROBUST, weighting="demos"), SPACE)
    sizes = [3, 5, 7]
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, n, GRID, SP, i).session_id for i, n in enumerate(sizes)]
    base = grid_groups()
    w = aggregation_weights("demos", sizes)
    honest = [shifted(base, 0.1), shifted(base, 0.2)]
    reference = None
    for r in (1, 2):
        attacker = {g: {n: t * -40.0 for n, t in ts.items()} for g, ts in honest[1].items()}
        updates = [honest[0], honest[1], attacker]
        expected = aggregate(updates, w, ["reward", "critic"], robust, reference)
        c.open_round()
        nan = shifted(attacker, 0.0)
        nan["critic"]["q"][1, 1] = float("nan")
        with pytest.raises(RefusedError, match="NaN"):
            push_all(c, sids[2], r, f"bad{r}", nan)
        for i in (2, 0, 1):  # another order than aggregate's
            assert push_all(c, sids[i], r, f"n{r}{i}", updates[i]).complete
        c.close_round()
        for g, ts in expected.items():
            for n, t in ts.items():
                assert torch.equal(c.global_groups[g][n], t), (r, g, n)
        # The median ignores the attacker: every coordinate lies between the honest ones.
        theta = c.global_groups["reward"]["theta"]
        lo = torch.minimum(honest[0]["reward"]["theta"], honest[1]["reward"]["theta"])
        hi = torch.maximum(honest[0]["reward"]["theta"], honest[1]["reward"]["theta"])
        assert bool(((theta >= lo) & (theta <= hi)).all()), (theta, lo, hi)
        reference = {g: {n: t.clone() for n, t in ts.items()} for g, ts in c.global_groups.items()}
        honest = [shifted(h, 0.05) for h in honest]
    plain = aggregate(updates, w, ["reward", "critic"])
    assert float((plain["reward"]["theta"] - base["reward"]["theta"]).abs().max()) > 1.0


# ---------------------------------------------------------------------------------------------
# Attacks.

def test_attacks_by_hand() -> None:
    ref = {"w": vec(1.0, 1.0), "n": torch.tensor(3)}
    x = {"w": vec(2.0, 3.0), "n": torch.tensor(3)}  # delta (1, 2)
    gen = torch.Generator().manual_seed(0)
    assert poison_group(x, ref, "scale", 10.0, gen)["w"].tolist() == [11.0, 21.0]
    assert poison_group(x, ref, "sign_flip", 4.0, gen)["w"].tolist() == [-3.0, -7.0]
    noisy = torch.stack([poison_group(x, ref, "random", 10.0, gen)["w"] for _ in range(4000)])
    rms = (1.0 + 4.0) ** 0.5 / 2**0.5  # RMS of the honest delta
    assert abs(float(noisy.std()) - 10 * rms) < 0.05 * 10 * rms
    assert abs(float(noisy.mean()) - 1.0) < 0.5
    assert int(poison_group(x, ref, "random", 10.0, gen)["n"]) == 3
    assert AttackConfig(kind="scale", clients=3).clients == (3,)
    with pytest.raises(ValidationError):
        AttackConfig(kind="flip")


# ---------------------------------------------------------------------------------------------
# The experiment: 5 non-iid clients on the gridworld, client 2 (the medium expert) poisoned.

ROUNDS = 20


@pytest.fixture(scope="module")
def five(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from fmlirl.irl.bench_poison import RULES, five_client_shards, run_case

    shards = five_client_shards(GRID, tmp_path_factory.mktemp("shards"))
    clean = run_case(GRID, shards, ROUNDS, RULES["mean"], AttackConfig())
    return {"shards": shards, "clean": clean, "run": run_case, "rules": RULES}


@pytest.mark.parametrize("kind", ["scale", "sign_flip", "random"])
def test_poisoned_client_breaks_the_mean_but_not_the_median(five: dict[str, Any], kind: str) -> None:
    """Measured (20 rounds; true return of the clean plain-mean run 0.655, random policy -1.219,
    the worst client's expert -0.135), normalised return with client 2 poisoned:

    =========  =====  ======
    attack     mean   median
    =========  =====  ======
    scale 30   -0.68  1.045
    flip 4     -1.54  1.077
    random 10   0.41  1.070
    =========  =====  ======

    The mean ends below the least skilled demonstrator (true returns -2.50, -4.10, -0.46); the
    median stays above the clean run. 40-round numbers, trimmed mean and the case of the best
    expert poisoned (where the median does not hold): docs/robust-aggregation.md.
    """
    from fmlirl.irl.bench_poison import ATTACKS, normalised

    clean, rand = five["clean"]["true_return_mean"], five["clean"]["random_return"]
    attack = AttackConfig(kind=kind, clients=(2,), strength=ATTACKS[kind])
    score = {rule: normalised(five["run"](GRID, five["shards"], ROUNDS, five["rules"][rule],
                                          attack)["true_return_mean"], rand, clean)
             for rule in ("mean", "median")}
    worst_expert = min(s.meta["mean_return"] for s in five["shards"])
    mean_return = score["mean"] * (clean - rand) + rand
    assert score["mean"] < 0.5 and mean_return < worst_expert, score  # collapsed
    assert score["median"] >= 0.95, score


def test_attack_needs_a_federation_and_real_clients_and_is_recorded() -> None:
    from fmlirl.common.aggregation import AggregateMode
    from fmlirl.common.config import ConfigError
    from fmlirl.common.shards import load_shard
    from fmlirl.irl.federation import RunSpec, simulate

    from .conftest import bundled

    shards = [load_shard(p, SPACE) for p in bundled(GRID)]
    for mode, clients, match in [(AggregateMode.DUAL, (3,), r"clients 0\.\.2"),
                                 (AggregateMode.NONE, (0,), "aggregates none")]:
        spec = RunSpec(GRID, shards, 1, 1, mode, attack=AttackConfig(kind="scale", clients=clients))
        with pytest.raises(ConfigError, match=match):
            simulate(spec, progress=False)
    attack = AttackConfig(kind="sign_flip", clients=(1,), strength=4.0)
    summary = simulate(RunSpec(GRID, shards, 1, 1, attack=attack, robust=RobustConfig(reward="median")),
                       progress=False)
    assert summary["attack"]["kind"] == "sign_flip" and summary["robust"]["reward"] == "median"
    assert "attack" not in simulate(RunSpec(GRID, shards, 1, 1), progress=False)
