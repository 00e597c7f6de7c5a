"""A client's own privacy budget (``fml-client --max-epsilon``, irl/dp.py's PrivacyBudget): its
ledger counts every noisy step taken, a retried round included, in a strict-JSON file that
recomputes; the client refuses a run whose settings would spend beyond its budget and leaves
before the round that would."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from fmlirl.client.session import ClientError, RejoinError, run_client
from fmlirl.common.secagg import PrivacyConfig
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.dp import Accountant, BudgetSpentError, DPConfig, LedgerError, PrivacyBudget, epsilon_of
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.proto.v1 import federation_pb2 as pb

DP = DPConfig(noise_multiplier=3.0, sample_rate=0.5, clip=10.0)
T = 3


class FakeSession:
    """What run_client needs of a Session, answering as a server of ``rounds`` rounds of T local
    steps would; ``lose_push`` lists rounds whose first push meets a server that forgot us (it
    restarted): the client rejoins and the server, resumed, hands it the same round again."""

    def __init__(self, learner: LearnerConfig, rounds: int, lose_push: frozenset[int] = frozenset(),
                 privacy: PrivacyConfig | None = None) -> None:
        self.shard = load_shard(bundled_shards(GRIDWORLD_ID)[0], space_spec(GRIDWORLD_ID))
        self.client_id, self.last_answer = "c0", time.monotonic()
        self.join_reply = pb.JoinReply(heartbeat_interval_s=60)
        self.privacy = privacy or PrivacyConfig()
        self.learner, self.rounds, self.lose_push = learner, rounds, set(lose_push)
        self.round_done, self.joins, self.left = 0, 0, False
        self.pushes: list[int] = []

    def join(self) -> pb.JoinReply:
        self.joins += 1
        return pb.JoinReply(accepted=True, session_id="s", current_round=self.round_done + 1,
                            local_steps=T, groups=["reward", "critic"], seed=0, client_index=0,
                            learner_config_json=self.learner.model_dump_json())

    def fetch(self, want: int, spec: Any) -> tuple[pb.RoundChunk, dict[str, Any]]:
        finished = want > self.rounds
        return pb.RoundChunk(ready=True, round=want, local_steps=T, selected=not finished,
                             finished=finished), {}

    def push(self, round_: int, groups: Any, metrics: Any, steps: int,
             reference: Any = None) -> bool:
        if round_ in self.lose_push:
            self.lose_push.discard(round_)
            raise RejoinError("unknown session (the server restarted)")
        self.pushes.append(round_)
        self.round_done = round_
        return True

    def heartbeat(self, *a: Any, **kw: Any) -> pb.HeartbeatReply:
        self.last_answer = time.monotonic()
        return pb.HeartbeatReply()

    def leave(self) -> None:
        self.left = True


def _budget(tmp_path: Path, max_epsilon: float, sha: str = "a" * 64,
            accountant: Accountant = "rdp") -> PrivacyBudget:
    return PrivacyBudget(tmp_path / "ledger.json", max_epsilon, 1e-5, accountant, sha)


def test_a_retried_round_is_counted(tmp_path: Path) -> None:
    """Round 2's push meets a restarted server: the client rejoins and trains round 2 again.
    Its ledger counts the 4 rounds' steps it took (4 x T), not the 3 rounds the server closed,
    and the file recomputes to the epsilon it records."""
    fake = FakeSession(LearnerConfig(dp=DP), rounds=3, lose_push=frozenset({2}))
    budget = _budget(tmp_path, 100.0)
    assert run_client(fake, GRIDWORLD_ID, budget=budget) == 0  # type: ignore[arg-type]
    assert fake.pushes == [1, 2, 3] and fake.joins == 2
    assert fake.noisy.taken == 4 * T  # type: ignore[attr-defined]
    doc = json.loads((tmp_path / "ledger.json").read_text())
    assert doc["steps"] == 4 * T and doc["neighbours"] == "replace-one"
    assert doc["mechanisms"] == [{"noise_multiplier": 3.0, "sample_rate": 0.5, "clip": 10.0,
                                  "steps": 4 * T}]
    recomputed = epsilon_of([(m["noise_multiplier"], m["sample_rate"], m["steps"])
                             for m in doc["mechanisms"]], doc["delta"], doc["accountant"])
    assert recomputed == doc["epsilon"] > epsilon_of([(3.0, 0.5, 3 * T)], 1e-5, "rdp")


def test_the_client_refuses_settings_beyond_its_budget(tmp_path: Path) -> None:
    """No DP, a declared target beyond the budget, or a first round that does not fit: refused
    at join, nothing trained or counted, and the client leaves."""
    cases = [(LearnerConfig(), None, r"no differential privacy"),
             (LearnerConfig(dp=DP), PrivacyConfig(dp_epsilon=5.0), r"target of epsilon 5"),
             (LearnerConfig(dp=DPConfig(noise_multiplier=0.3)), None, r"beyond --max-epsilon 2")]
    for learner, privacy, message in cases:
        fake = FakeSession(learner, rounds=3, privacy=privacy)
        with pytest.raises(ClientError, match=message):
            run_client(fake, GRIDWORLD_ID, budget=_budget(tmp_path, 2.0))  # type: ignore[arg-type]
        assert fake.pushes == [] and fake.left
        assert not (tmp_path / "ledger.json").exists()


def test_the_client_leaves_once_its_budget_is_spent_and_a_later_run_is_refused(
        tmp_path: Path) -> None:
    """A budget that holds exactly two rounds: the client trains and pushes rounds 1 and 2 and
    leaves before round 3; its next run, with the same ledger, is refused at join."""
    two = epsilon_of([(DP.noise_multiplier, DP.sample_rate, 2 * T)], 1e-5, "rdp")
    three = epsilon_of([(DP.noise_multiplier, DP.sample_rate, 3 * T)], 1e-5, "rdp")
    limit = (two + three) / 2
    fake = FakeSession(LearnerConfig(dp=DP), rounds=5)
    with pytest.raises(ClientError, match=r"beyond --max-epsilon"):
        run_client(fake, GRIDWORLD_ID, budget=_budget(tmp_path, limit))  # type: ignore[arg-type]
    assert fake.pushes == [1, 2] and fake.left
    assert json.loads((tmp_path / "ledger.json").read_text())["steps"] == 2 * T
    again = FakeSession(LearnerConfig(dp=DP), rounds=5)
    with pytest.raises(ClientError, match=r"spent so far"):
        run_client(again, GRIDWORLD_ID, budget=_budget(tmp_path, limit))  # type: ignore[arg-type]
    assert again.pushes == []


def test_the_ledger_is_strict_json_and_its_shards_own(tmp_path: Path) -> None:
    b = _budget(tmp_path, 10.0)
    b.charge(DP, 4)
    b.charge(DP.model_copy(update={"noise_multiplier": 5.0}), 2)
    b.charge(DP, -1)  # steps charged but not taken are given back
    text = (tmp_path / "ledger.json").read_text()
    doc = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert [m["steps"] for m in doc["mechanisms"]] == [3, 2] and doc["steps"] == 5
    assert _budget(tmp_path, 10.0).epsilon() == b.epsilon() == doc["epsilon"]
    with pytest.raises(LedgerError, match=r"another shard"):
        _budget(tmp_path, 10.0, sha="b" * 64)
    with pytest.raises(BudgetSpentError, match=r"per trajectory and cannot add"):
        b.check(DP.model_copy(update={"unit": "transition"}), 1)
    (tmp_path / "ledger.json").write_text(text.replace(str(doc["epsilon"]), "NaN"))
    with pytest.raises(LedgerError, match=r"not a privacy ledger"):
        _budget(tmp_path, 10.0)
    assert math.isfinite(b.epsilon())


def test_fml_client_refuses_a_bad_ledger_before_connecting(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from fmlirl.client.main import main

    ledger = tmp_path / "l.json"
    ledger.write_text('{"version": 1, "epsilon": Infinity}')
    shard = str(bundled_shards(GRIDWORLD_ID)[0])
    assert main(["--data", shard, "--server", "127.0.0.1:9", "--insecure", "--max-epsilon", "1",
                 "--privacy-ledger", str(ledger)]) == 2
    assert "not a privacy ledger" in capsys.readouterr().err
    assert main(["--data", shard, "--server", "127.0.0.1:9", "--insecure",
                 "--privacy-ledger", str(ledger)]) == 2
