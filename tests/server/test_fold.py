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
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups
from fmlirl.proto.v1 import federation_pb2 as pb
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


def test_bytes_on_the_wire_are_the_messages_that_carried_the_round(grid: Grid,
                                                                   tmp_path: Path) -> None:
    c, sids = _two_clients(grid, tmp_path)
    ups = [grid.shifted(grid.groups(), 0.5), grid.shifted(grid.groups(), -2.0)]
    sent_in = 0
    for k, up in enumerate(ups):
        for chunk in chunk_groups(up, 512):  # several chunks an update, one retried
            msg = pb.UpdateChunk(session_id=sids[k], round=1, nonce=f"n{k}", chunk=chunk,
                                 metrics={"irl/reward_gap": 1.0}, num_local_steps=1)
            size = msg.ByteSize() + 5
            c.push(sids[k], 1, f"n{k}", chunk, {"irl/reward_gap": 1.0}, 1, wire_bytes=size)
            sent_in += size
            if chunk.index == 0 and chunk.total > 1:  # a retried chunk crossed the wire too
                c.push(sids[k], 1, f"n{k}", chunk, {"irl/reward_gap": 1.0}, 1, wire_bytes=size)
                sent_in += size
    c.sent(1, 1000)
    c.sent(1, 234)
    c.sent(0, 99)  # another round's: not this one's
    row = c.close_round()
    raw = {g: sum(t.numel() * t.element_size() for t in ts.values()) for g, ts in ups[0].items()}
    assert row["raw_bytes"] == raw
    assert abs(sum(row["wire_bytes_in"].values()) - sent_in) <= len(raw)  # shares, rounded
    for g in raw:
        assert row["wire_ratio_in"][g] == round(row["wire_bytes_in"][g] / (2 * raw[g]), 6) > 1
    assert row["wire_ratio_out"] == {}  # no fetch of round 1's model counted (fetches 0)


class _Counting(threading.Condition):
    """A condition that counts its wake-ups of the run thread."""

    def __init__(self) -> None:
        super().__init__()
        self.wakes = 0

    def notify_all(self) -> None:
        self.wakes += 1
        super().notify_all()


def test_the_run_thread_is_woken_by_a_round_complete_or_an_evaluation_not_by_liveness(
        grid: Grid, tmp_path: Path) -> None:
    """With N clients, a wake-up per heartbeat and per upload costs the server N of them each
    round; the run thread needs one when the round has every update and one per evaluation
    (it rescans on its own every poll_s, which is how a revived session is seen)."""
    c, sids = _two_clients(grid, tmp_path)
    c.cond = cond = _Counting()
    for _ in range(50):
        assert c.heartbeat(sids[0], 1, 0, {}, local_step=1, local_steps=1) == (1, False)
    grid.push_all(c, sids[0], 1, "a1", grid.groups())
    assert cond.wakes == 0 and not c.round_complete()
    grid.push_all(c, sids[1], 1, "b1", grid.groups())
    assert cond.wakes == 1 and c.round_complete()
    c.close_round()
    woken = cond.wakes
    c.heartbeat(sids[0], 2, 1, {"eval/true_return": 1.0})  # an evaluation of round 1
    assert cond.wakes == woken + 1
    c.heartbeat(sids[1], 2, 0, {"final/random_return": 0.0})  # a final report
    assert cond.wakes == woken + 2
    c.heartbeat(sids[1], 2, 0, {})
    assert cond.wakes == woken + 2


def test_a_site_is_training_once_it_has_the_round_s_model_without_a_heartbeat(
        grid: Grid, tmp_path: Path) -> None:
    """fml-client sends no progress heartbeat after its last local step (the push follows), so
    with T = 1 it sends none: the status must show it training from its fetch of the model."""
    c, sids = _two_clients(grid, tmp_path)

    def states() -> list[tuple[str, int | None]]:
        return [(s["state"], s["local_step"]) for s in c.ops_view()["sites"]]

    assert states() == [("waiting", None), ("waiting", None)]
    v = c.round_view(sids[0], 1, 0)
    while v.chunk.index < v.chunk.total - 1:
        v = c.round_view(sids[0], 1, v.chunk.index + 1)
    assert states() == [("training", 0), ("waiting", None)]
    c.heartbeat(sids[0], 1, 0, {}, local_step=2, local_steps=c.settings.local_steps)
    c.round_view(sids[0], 1, 0)  # fetched again: the progress heartbeat's step stays
    v = c.round_view(sids[0], 1, 0)
    while v.chunk.index < v.chunk.total - 1:
        v = c.round_view(sids[0], 1, v.chunk.index + 1)
    assert states()[0] == ("training", min(2, c.settings.local_steps))
    grid.push_all(c, sids[0], 1, "a1", grid.groups())
    assert states()[0][0] == "pushed"
