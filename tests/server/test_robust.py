"""Robust aggregation in the server: its settings from every source, a resumed run cannot switch
rules, and the Coordinator computes bit for bit what the simulation's ``aggregate`` computes."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import torch

from fmlirl.bench.attacks import AttackConfig
from fmlirl.common.aggregation import RobustConfig, aggregate, aggregation_weights
from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server.coordinator import Coordinator, RefusedError
from fmlirl.server.settings import ServerSettings, run_identity

if TYPE_CHECKING:
    from tests.server.conftest import Grid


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


def test_resumed_run_cannot_switch_rules(tmp_path: Path, grid: Grid) -> None:
    a = ServerSettings.model_validate({"run_dir": str(tmp_path)})
    b = ServerSettings.model_validate({"run_dir": str(tmp_path), "robust": {"reward": "median"}})
    assert run_identity(a) != run_identity(b)
    c = Coordinator(grid.settings(tmp_path), grid.space)
    c.open_round()
    assert c.round is not None
    c.round.deadline = 0.0
    c.close_round()  # a checkpoint on disk
    with pytest.raises(ValueError, match="robust"):
        Coordinator(grid.settings(tmp_path, robust={"critic": "median"}), grid.space)


# ---------------------------------------------------------------------------------------------
# The server computes what the simulation computes.

ROBUST = {"reward": "median", "critic": "trimmed_mean", "trim_fraction": 0.34, "clip_factor": 2.0}


def test_server_matches_aggregate_and_a_poisoned_update_is_outvoted(tmp_path: Path, grid: Grid) -> None:
    robust = RobustConfig.model_validate(ROBUST)
    c = Coordinator(grid.settings(tmp_path, robust=ROBUST, weighting="demos"), grid.space)
    sizes = [3, 5, 7]
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, n, GRID, grid.sp, i).session_id for i, n in enumerate(sizes)]
    base = grid.groups()
    w = aggregation_weights("demos", sizes)
    honest = [grid.shifted(base, 0.1), grid.shifted(base, 0.2)]
    reference = None
    for r in (1, 2):
        attacker = {g: {n: t * -40.0 for n, t in ts.items()} for g, ts in honest[1].items()}
        updates = [honest[0], honest[1], attacker]
        expected = aggregate(updates, w, ["reward", "critic"], robust, reference)
        c.open_round()
        nan = grid.shifted(attacker, 0.0)
        nan["critic"]["q"][1, 1] = float("nan")
        with pytest.raises(RefusedError, match="NaN"):
            grid.push_all(c, sids[2], r, f"bad{r}", nan)
        for i in (2, 0, 1):  # another order than aggregate's
            assert grid.push_all(c, sids[i], r, f"n{r}{i}", updates[i]).complete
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
        honest = [grid.shifted(h, 0.05) for h in honest]
    plain = aggregate(updates, w, ["reward", "critic"])
    assert float((plain["reward"]["theta"] - base["reward"]["theta"]).abs().max()) > 1.0


