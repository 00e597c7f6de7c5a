"""Folding an update outside the coordinator's lock: other calls go on meanwhile, a round that
closes while an update is checked refuses it cleanly, and pushes from threads at once count each
update exactly once."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest
import torch

from fmlirl.common.aggregation import weighted_mean
from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.server.coordinator import Coordinator, RefusedError
from fmlirl.server.rounds import Code, OpenRound
from tests.server.conftest import Grid


def _two_clients(grid: Grid, tmp_path: Path) -> tuple[Coordinator, list[str]]:
    c = Coordinator(grid.settings(tmp_path), grid.space)
    sids = [c.join(cid, PROTOCOL_VERSION, 5, grid.env, grid.sp, i).session_id
            for i, cid in enumerate(["a", "b"])]
    c.open_round()
    return c, sids


def test_heartbeats_are_answered_while_an_update_is_checked(grid: Grid, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    c, sids = _two_clients(grid, tmp_path)
    original = OpenRound.validate
    answered: list[tuple[int, bool]] = []

    def validate(*args: Any, **kw: Any) -> Any:
        # Another thread takes the coordinator's lock while this one checks the update: were the
        # check under the lock, the heartbeat would wait for it (and time out here).
        t = threading.Thread(target=lambda: answered.append(c.heartbeat(sids[1], 1, 0, {})))
        t.start()
        t.join(timeout=10)
        assert not t.is_alive(), "a heartbeat waited for the update's check"
        return original(*args, **kw)

    monkeypatch.setattr(OpenRound, "validate", staticmethod(validate))
    res = grid.push_all(c, sids[0], 1, "a1", grid.groups())
    assert res is not None and res.complete and answered == [(1, False)]
    assert c.round is not None and 0 in c.round.arrived


def test_round_closed_while_an_update_is_checked_refuses_it_and_keeps_the_model(
        grid: Grid, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    c, sids = _two_clients(grid, tmp_path)
    grid.push_all(c, sids[1], 1, "b1", grid.shifted(grid.groups(), 1.0))
    original = OpenRound.validate

    def validate(*args: Any, **kw: Any) -> Any:
        c.close_round()  # the round's deadline passes while client a's update is checked
        return original(*args, **kw)

    monkeypatch.setattr(OpenRound, "validate", staticmethod(validate))
    with pytest.raises(RefusedError) as err:
        grid.push_all(c, sids[0], 1, "a1", grid.groups())
    assert err.value.code is Code.FAILED_PRECONDITION and "stale round 1" in str(err.value)
    assert "a1" not in c.state.nonces and "b1" in c.state.nonces
    want = grid.shifted(grid.groups(), 1.0)  # the round's model: client b's update alone
    for g, ts in want.items():
        for n, t in ts.items():
            assert torch.equal(c.global_groups[g][n], t), (g, n)


def test_pushes_from_threads_at_once_count_each_update_once(grid: Grid, tmp_path: Path) -> None:
    c, sids = _two_clients(grid, tmp_path)
    ups = [grid.shifted(grid.groups(), 0.5), grid.shifted(grid.groups(), -2.0)]
    errors: list[BaseException] = []

    def push(k: int) -> None:
        try:
            for _ in range(3):  # the same nonce again: counted once, then duplicates
                grid.push_all(c, sids[k], 1, f"n{k}", ups[k])
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=push, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and c.round_complete()
    assert c.state.nonces.count("n0") == 1 and c.state.nonces.count("n1") == 1
    c.close_round()
    mean = {g: weighted_mean([u[g] for u in ups], [1.0, 1.0]) for g in ups[0]}
    for g, ts in mean.items():
        for n, t in ts.items():
            torch.testing.assert_close(c.global_groups[g][n], t, rtol=0, atol=1e-6)
