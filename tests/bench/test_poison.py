"""The poisoning experiment: attacks by hand, one poisoned client of five breaks the plain mean but
not the median, and the simulation's checks and record of an attack."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from pydantic import ValidationError

from fmlirl.bench.attacks import AttackConfig, Poisoner, poison_group
from fmlirl.common.aggregation import RobustConfig
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID


def vec(*xs: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.tensor(xs, dtype=dtype)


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
    from fmlirl.bench.poison import RULES, five_client_shards, run_case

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
    from fmlirl.bench.poison import ATTACKS, normalised

    clean, rand = five["clean"]["true_return_mean"], five["clean"]["random_return"]
    attack = AttackConfig(kind=kind, clients=(2,), strength=ATTACKS[kind])
    score = {rule: normalised(five["run"](GRID, five["shards"], ROUNDS, five["rules"][rule],
                                          attack)["true_return_mean"], rand, clean)
             for rule in ("mean", "median")}
    worst_expert = min(s.meta["mean_return"] for s in five["shards"])
    mean_return = score["mean"] * (clean - rand) + rand
    assert score["mean"] < 0.5 and mean_return < worst_expert, score  # collapsed
    assert score["median"] >= 0.95, score


def test_attack_needs_a_federation_and_real_clients_and_is_recorded(
        bundled: Callable[[str], list[Path]]) -> None:
    from fmlirl.common.aggregation import AggregateMode
    from fmlirl.common.config import ConfigError
    from fmlirl.common.shards import load_shard
    from fmlirl.irl.config import RunSettings
    from fmlirl.irl.federation import simulate

    shards = [load_shard(p) for p in bundled(GRID)]
    one = RunSettings(env=GRID, rounds=1, local_steps=1)
    for mode, clients, match in [(AggregateMode.DUAL, (3,), r"clients 0\.\.2"),
                                 (AggregateMode.NONE, (0,), "aggregates none")]:
        attack = Poisoner(AttackConfig(kind="scale", clients=clients), 0)
        with pytest.raises(ConfigError, match=match):
            simulate(one.model_copy(update={"aggregate": mode}), shards, progress=False, transforms=[attack])
    attack = Poisoner(AttackConfig(kind="sign_flip", clients=(1,), strength=4.0), 0)
    median = RunSettings(env=GRID, rounds=1, local_steps=1, robust=RobustConfig(reward="median"))
    summary = simulate(median, shards, progress=False, transforms=[attack]).summary
    assert summary["update_transforms"][0]["attack"]["kind"] == "sign_flip"
    assert summary["robust"]["reward"] == "median"
    assert "update_transforms" not in simulate(one, shards, progress=False).summary
