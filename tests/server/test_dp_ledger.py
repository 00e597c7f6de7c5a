"""Differential privacy in a networked run: the ledger in every row, in state.json (a resumed
run goes on from it) and in summary.json, never beyond the target; and the shard's mean return,
a statistic of the demonstrations, neither sent by the client nor kept by the server."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from fmlirl.client.session import Session
from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.irl.dp import spent
from fmlirl.server.checkpoint import read_state
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.service import start_server
from tests.server.conftest import Grid

TARGET = {"privacy": {"dp_epsilon": 2.0, "dp_delta": 1e-5}}


def one_round(c: Coordinator, grid: Grid, sids: list[str], groups: Any) -> None:
    r = c.open_round()
    for k, sid in enumerate(sids):
        res = grid.push_all(c, sid, r, f"n{r}-{k}", grid.shifted(groups, 0.01 * k))
        assert res is not None and res.complete
    c.close_round()


def test_the_ledger_is_in_every_row_the_checkpoint_and_the_summary(tmp_path: Path,
                                                                    grid: Grid) -> None:
    settings = grid.settings(tmp_path, rounds=3, local_steps=1, **TARGET)
    assert settings.dp.enabled
    c = Coordinator(settings, grid.space)
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, 3, grid.env, grid.sp, i, 12.5).session_id
            for i in range(2)]
    assert [e.expert_return for e in c.state.roster.values()] == [None, None]
    groups = grid.groups()
    one_round(c, grid, sids, groups)
    state = read_state(settings.run_dir)
    assert state is not None and state.privacy["privacy_steps"] == 1
    first = state.privacy["privacy_epsilon"]
    assert first == spent(settings.dp, 1, 1e-5)
    # A restarted server resumes the ledger with the run.
    c2 = Coordinator(settings, grid.space)
    assert c2.state.privacy == state.privacy
    sids = [c2.join(f"c{i}", PROTOCOL_VERSION, 3, grid.env, grid.sp, i).session_id for i in range(2)]
    for _ in range(2):
        one_round(c2, grid, sids, groups)
    summary = c2.finish()
    rows = [json.loads(x) for x in (Path(settings.run_dir) / "metrics.jsonl").read_text().splitlines()]
    eps = [r["privacy_epsilon"] for r in rows]
    assert eps[0] == first and eps == sorted(eps) and len(set(eps)) == 3
    assert summary["privacy_epsilon"] == eps[-1] <= 2.0
    assert summary["privacy_steps"] == 3 and summary["expert_return_per_client"] == [None, None]
    final = read_state(settings.run_dir)
    assert final is not None and final.privacy["privacy_epsilon"] == eps[-1]
    # The operators' view shows it.
    from fmlirl.server.ops import FederationCollector

    gauges = {m.name: m.samples[0].value for m in FederationCollector(c2.ops_view, dict).collect()
              if m.samples}
    assert gauges["fmlirl_privacy_epsilon"] == eps[-1]


@pytest.mark.parametrize("private", [True, False])
def test_the_client_sends_its_mean_return_only_to_a_run_without_dp(
        tmp_path: Path, grid: Grid, monkeypatch: pytest.MonkeyPatch, private: bool) -> None:
    settings = grid.settings(tmp_path, insecure=True, **(TARGET if private else {}))
    c = Coordinator(settings, grid.space)
    seen: list[float | None] = []
    join = Coordinator.join

    def recording(self: Coordinator, *a: Any, **kw: Any) -> Any:
        seen.append(a[6] if len(a) > 6 else kw.get("expert_return"))
        return join(self, *a, **kw)

    monkeypatch.setattr(Coordinator, "join", recording)
    handle, port = start_server(c, settings.learner_json(), "127.0.0.1", 0)
    try:
        shard = load_shard(grid.shard, grid.space)
        assert isinstance(shard.meta.get("mean_return"), float)
        s = Session(f"127.0.0.1:{port}", "c0", shard, grid.space, 0)
        s.join()
        s.close()
    finally:
        handle.stop(0).wait(10)
    entry = c.state.roster["c0"]
    if private:
        assert seen == [None] and entry.expert_return is None
    else:
        assert seen == [None, shard.meta["mean_return"]]
        assert entry.expert_return == shard.meta["mean_return"]


def test_a_round_retried_after_a_server_restart_is_counted(tmp_path: Path, grid: Grid) -> None:
    """A round handed out, then lost to a server crash, trains its clients' noisy steps into
    their optimiser state and replay buffer: the reopened round counts again (the count is
    checkpointed when the round opens), so the ledger is never below what the clients spent."""
    settings = grid.settings(tmp_path, rounds=3, local_steps=2, **TARGET)
    c = Coordinator(settings, grid.space)
    for i in range(2):
        c.join(f"c{i}", PROTOCOL_VERSION, 3, grid.env, grid.sp, i)
    assert c.open_round() == 1  # handed out ...
    state = read_state(settings.run_dir)
    assert state is not None and state.dp_steps == {"0": 2, "1": 2} and state.round_done == 0
    c2 = Coordinator(settings, grid.space)  # ... and lost: the server restarts from the checkpoint
    sids = [c2.join(f"c{i}", PROTOCOL_VERSION, 3, grid.env, grid.sp, i).session_id for i in range(2)]
    r = c2.open_round()
    assert r == 1  # round 1 again
    for k, sid in enumerate(sids):
        res = grid.push_all(c2, sid, r, f"n{r}-{k}", grid.shifted(grid.groups(), 0.01 * k), steps=2)
        assert res is not None and res.complete
    c2.close_round()
    state = read_state(settings.run_dir)
    assert state is not None and state.round_done == 1 and state.dp_steps == {"0": 4, "1": 4}
    assert state.privacy["privacy_steps"] == 4  # not 1 round x 2 steps
    assert state.privacy["privacy_epsilon"] == spent(settings.dp, 4, 1e-5)
