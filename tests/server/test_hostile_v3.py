"""Hostile input v3 (issue 37, item 2), one section per class, each from the class, not one
case: declared sample counts beyond a bound (b), client metric names that would land outside
the client's own entry of a row (c), and numbers that are each finite but whose aggregates are
not (d): refused or handled where they enter, and every file and page the server writes strict
JSON."""

from __future__ import annotations

import contextlib
import json
import math
import re
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import grpc
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry, generate_latest

from fmlirl.common.files import finite_json
from fmlirl.common.secagg_maths import FixedPoint
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups
from fmlirl.irl.records import add_evaluations, round_row
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.checkpoint import write_metrics
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.ops import FederationCollector, status_page
from fmlirl.server.refusals import Code, RefusedError
from fmlirl.server.registry import ClientRegistry, JoinBounds
from fmlirl.server.rounds import check_metrics
from fmlirl.server.secround import Phase
from fmlirl.server.service import start_server
from fmlirl.server.settings import ServerSettings
from tests.server.conftest import Grid, code_of, join_req

HUGE = 1.7e308
"""Finite; two of them overflow a float64 sum."""


def strict(text: str) -> Any:
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture
def served(tmp_path: Path, grid: Grid) -> Iterator[Any]:
    """A coordinator behind the real service (plaintext, no authentication), and its stub."""
    made: list[Any] = []

    def start(**kw: Any) -> tuple[Coordinator, pb_grpc.FederationStub]:
        c = Coordinator(grid.settings(tmp_path / str(len(made)), **kw), grid.space)
        handle, port = start_server(c, c.settings.learner_json(), "127.0.0.1", 0)
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        made.append((handle, channel))
        return c, pb_grpc.FederationStub(channel)

    yield start
    for handle, channel in made:
        channel.close()
        handle.stop(0).wait(10)


# ---------------------------------------------------------------------------------------------
# (b) Declared sample counts: bounded, and the client that would overflow is refused at join.

@pytest.mark.parametrize("size", [1001, 10**6, 2**53, 2**63 - 1, 2**64 - 1])
def test_a_count_beyond_max_shard_size_is_refused_at_join(served: Any, size: int) -> None:
    c, stub = served(weighting="demos", max_shard_size=1000)
    code, details = code_of(lambda: stub.Join(join_req("big", shard_size=size), timeout=10))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert f"shard_size {size}" in details and "max_shard_size (1000)" in details
    assert not c.state.roster and not c.sessions  # refused: nothing of it kept
    stub.Join(join_req("big", shard_size=1000), timeout=10)  # at the bound: taken
    assert [e.shard_size for e in c.state.roster.values()] == [1000]


def test_the_default_bound_holds_and_is_a_setting() -> None:
    s = ServerSettings()
    assert s.max_shard_size == 100_000 == JoinBounds().max_shard_size
    assert JoinBounds.of(ServerSettings(max_shard_size=7)).max_shard_size == 7
    with pytest.raises(ValueError):
        ServerSettings(max_shard_size=0)


@pytest.mark.parametrize("weighting", ["demos", "uniform"])
def test_under_secure_aggregation_the_client_that_would_overflow_is_refused_not_the_round(
        served: Any, weighting: str) -> None:
    """The masking field sums a total weight of at most its capacity: the client whose count
    takes the roster beyond it is refused at join, naming the field and the bound, and the
    rounds go on for the others (they were all abandoned before, for everyone)."""
    clip = 1024.0 if weighting == "demos" else 2.0 ** 37  # 1 a client: a tiny capacity
    privacy = {"secure_aggregation": True, "secagg_clip": clip, "secagg_frac_bits": 24}
    cap = FixedPoint(clip, 24).capacity()
    c, stub = served(weighting=weighting, privacy=privacy, max_shard_size=2**40)
    if weighting == "demos":
        sizes = {"a": cap - 10, "b": 11, "c": 10}  # b would take it 1 beyond; a + c is exactly it
    else:
        assert cap == 3
        sizes = {"a": 5, "b": 6, "c": 7, "d": 8}
    refused = "b" if weighting == "demos" else "d"
    for cid, size in sizes.items():
        if cid != refused:
            stub.Join(join_req(cid, shard_size=size), timeout=10)
            continue
        code, details = code_of(partial(stub.Join, join_req(cid, shard_size=size), timeout=10))
        assert code == grpc.StatusCode.FAILED_PRECONDITION
        assert f"shard_size {size}" in details and "secure aggregation" in details
        assert str(cap) in details
    assert sorted(c.state.roster) == sorted(set(sizes) - {refused})
    c.open_round()
    assert c.round is not None and c.round.secure is not None
    assert c.round.secure.phase is not Phase.ABANDONED
    assert sum(c.round.secure.weights.values()) <= cap


def test_settings_that_cannot_sum_min_clients_are_refused_at_start() -> None:
    with pytest.raises(ValueError, match="min_clients"):
        ServerSettings(privacy={"secure_aggregation": True, "secagg_frac_bits": 52},
                       min_clients=2)


@settings(max_examples=150, deadline=None)
@given(cap=st.integers(1, 10**6), top=st.integers(1, 10**6), by_count=st.booleans(),
       joins=st.lists(st.tuples(st.sampled_from("abcdefgh"), st.integers(1, 2 * 10**6)),
                      max_size=20))
def test_joins_keep_every_count_and_the_roster_total_within_bounds(
        cap: int, top: int, by_count: bool, joins: list[tuple[str, int]]) -> None:
    """Any sequence of joins: what is taken is within the bounds, a refusal changes nothing,
    and a join is refused only when it would break a bound (or changes a client's count)."""
    reg = ClientRegistry({}, lambda: 0.0, 60.0, JoinBounds(top, cap, by_count))

    def total() -> int:
        return sum(e.shard_size for e in reg.roster.values()) if by_count else len(reg.roster)

    for cid, size in joins:
        before = {k: (e.index, e.shard_size) for k, e in reg.roster.items()}
        old = reg.roster.get(cid)
        try:
            reg.join(cid, size, None, None)
        except RefusedError as e:
            assert e.code is Code.FAILED_PRECONDITION
            assert {k: (e.index, e.shard_size) for k, e in reg.roster.items()} == before
            grows = old is None and total() + (size if by_count else 1) > cap
            assert size > top or grows or (old is not None and old.shard_size != size)
            continue
        assert size <= top and total() <= cap


# ---------------------------------------------------------------------------------------------
# (c) Client metrics: their own namespace, only ever in their own entry.

SERVER_FIELDS = ["client", "round", "clients", "updates", "selected", "missing", "bytes_in",
                 "true_return_mean", "irl/reward_gap_mean", "wall_seconds", "secagg",
                 "local_steps_done", "eval_reports", "received", "privacy_epsilon"]
HOSTILE_NAMES = [*[n for n in SERVER_FIELDS if "/" not in n], "irl_reward_gap_mean", "/x",
                 "irl/", "IRL/x", "a b/c", "irl/x y", "irl\n/x", "1/x", "irl//x", "irl/é",
                 "eval/true_return", "final/env_steps", "eval/x", "final/random_return"]


@pytest.fixture
def coord(tmp_path: Path, grid: Grid) -> tuple[Coordinator, list[str]]:
    c = Coordinator(grid.settings(tmp_path, min_clients=3, rounds=2, eval_every=1), grid.space)
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, 3, grid.env, grid.sp, i,
                   expert_return=HUGE).session_id for i in range(3)]
    c.open_round()
    return c, sids


def _push(c: Coordinator, sid: str, r: int, nonce: str, groups: Any,
          metrics: dict[str, float]) -> Any:
    res = None
    for chunk in chunk_groups(groups, 1 << 20):
        res = c.push(sid, r, nonce, chunk, metrics, 1)
    return res


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_an_update_s_metric_outside_a_client_namespace_is_refused(
        coord: tuple[Coordinator, list[str]], grid: Grid, name: str) -> None:
    c, sids = coord
    with pytest.raises(RefusedError) as e:
        _push(c, sids[0], 1, "n", grid.groups(), {"irl/reward_gap": 1.0, name: 2.0})
    assert e.value.code is Code.INVALID_ARGUMENT and "metric" in str(e.value)
    assert c.round is not None and not c.round.arrived
    if not name.startswith(("eval/", "final/")):  # a report of an evaluation may carry those
        with pytest.raises(RefusedError):
            c.heartbeat(sids[0], 1, 0, {name: 2.0})


def test_accepted_metrics_land_in_the_client_s_own_entry(
        coord: tuple[Coordinator, list[str]], grid: Grid) -> None:
    c, sids = coord
    # Client 0 first files a number under another site's index (refused), then its own.
    with contextlib.suppress(RefusedError):
        _push(c, sids[0], 1, "n-bad", grid.groups(), {"irl/reward_gap": 9.0, "client": 2.0})
    for i, sid in enumerate(sids):
        _push(c, sid, 1, f"n{i}", grid.groups(), {"irl/reward_gap": float(i), "sac/x.y-z": 1.0})
    row = c.close_round()
    assert [e["client"] for e in row["clients"]] == [0, 1, 2]
    assert all(set(e) == {"client", "irl/reward_gap", "sac/x.y-z"} for e in row["clients"])


def test_simulate_s_rows_keep_their_fields_whatever_the_metrics_are_called() -> None:
    """The same rule where fml simulate builds its rows (no server in between)."""
    row = round_row(1, 1, {0: {"client": 5.0, "irl/reward_gap": 1.0}, 1: {"irl/reward_gap": 3.0}})
    assert [e["client"] for e in row["clients"]] == [0, 1]
    assert row["irl/reward_gap_mean"] == 2.0
    add_evaluations(row, {1: {"client": 0.0, "eval/true_return": 4.0}})
    assert row["clients"] == [{"client": 0, "irl/reward_gap": 1.0},
                              {"client": 1, "irl/reward_gap": 3.0, "eval/true_return": 4.0}]
    assert row["true_return_mean"] == 4.0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.dictionaries(st.one_of(st.sampled_from(HOSTILE_NAMES + SERVER_FIELDS),
                                          st.text(max_size=12)),
                                st.floats(allow_nan=False, allow_infinity=False), max_size=6),
                min_size=1, max_size=4))
def test_whatever_a_client_names_its_metrics_its_numbers_stay_in_its_entry(
        per_client: list[dict[str, float]]) -> None:
    accepted: dict[int, dict[str, float]] = {}
    for i, metrics in enumerate(per_client):
        try:
            check_metrics(metrics, training=True)
        except RefusedError:
            continue
        accepted[i] = metrics
    row = round_row(3, 2, accepted)
    add_evaluations(row, {})
    assert [e["client"] for e in row["clients"]] == sorted(accepted)
    for e in row["clients"]:
        assert {k: v for k, v in e.items() if k != "client"} == accepted[e["client"]]
    assert all("/" in k for i in accepted for k in accepted[i])
    assert set(row) <= {"round", "local_steps_done", "clients", *(f"{k}_mean" for m in
                                                                  accepted.values() for k in m)}


# ---------------------------------------------------------------------------------------------
# (d) Aggregates of finite values are finite or not written; every JSON we write is strict.

def test_huge_finite_metrics_give_finite_aggregates_and_strict_files_and_pages(
        coord: tuple[Coordinator, list[str]], grid: Grid) -> None:
    c, sids = coord
    for r in (1, 2):
        if r == 2:
            c.open_round()
        for i, sid in enumerate(sids):
            sign = -1.0 if i == 2 and r == 2 else 1.0
            _push(c, sid, r, f"n{r}{i}", grid.groups(),
                  {"irl/reward_gap": sign * HUGE, "irl/reward_loss": HUGE, "irl/grad_norm": HUGE})
        c.close_round()
        for sid in sids:
            c.heartbeat(sid, r + 1, r, {"eval/true_return": HUGE, "final/env_steps": HUGE})
    c.finish()
    run = Path(c.settings.run_dir)
    state = strict((run / "state.json").read_text())
    rows = [strict(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    summary = strict((run / "summary.json").read_text())
    assert [r["round"] for r in rows] == [1, 2] == [r["round"] for r in state["history"]]
    for row in rows:
        for key in ("irl/reward_gap_mean", "irl/reward_loss_mean", "irl/grad_norm_mean",
                    "true_return_mean"):
            assert math.isfinite(row[key]), (key, row[key])
        assert row["true_return_mean"] == pytest.approx(HUGE)
    assert rows[1]["irl/reward_gap_mean"] == pytest.approx(HUGE / 3)
    assert summary["true_return_mean"] == pytest.approx(HUGE)
    view = c.ops_view()
    strict(json.dumps(view, allow_nan=False))
    page = status_page(view)
    assert not re.search(r"\b(inf|nan)\b", page, re.I), re.findall(r".{40}\b(?:inf|nan)\b", page, re.I)
    reg = CollectorRegistry(auto_describe=False)
    reg.register(FederationCollector(c.ops_view, dict))
    text = generate_latest(reg).decode()
    assert "Inf" not in text and "NaN" not in text


def test_a_model_aggregate_that_overflows_is_not_taken(
        coord: tuple[Coordinator, list[str]], grid: Grid) -> None:
    """Each update finite (float64 coordinates near the largest double), their sum not: the
    global model stays as it was, and the row says why."""
    c, sids = coord
    huge = {g: {n: t * 0 + HUGE for n, t in ts.items()} for g, ts in grid.groups().items()}
    for i, sid in enumerate(sids):
        _push(c, sid, 1, f"n{i}", huge, {"irl/reward_gap": 1.0})
    row = c.close_round()
    assert c.global_groups == {}  # round 1's model: none, as before the round
    assert "not finite" in row["aggregate_refused"]
    strict((Path(c.settings.run_dir) / "state.json").read_text())


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_whatever_non_finite_number_a_row_holds_the_files_stay_strict(
        tmp_path: Path, bad: float) -> None:
    history = [{"round": 1, "x": bad, "clients": [{"client": 0, "irl/a": bad, "irl/b": 1.0}],
                "list": [1.0, bad], "nested": {"deep": {"v": bad}}}]
    write_metrics(tmp_path, history)
    (line,) = (tmp_path / "metrics.jsonl").read_text().splitlines()
    row = strict(line)
    assert row == {"round": 1, "clients": [{"client": 0, "irl/b": 1.0}], "list": [1.0, None],
                   "nested": {"deep": {}}}
    assert strict(finite_json(bad, "top")) is None


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=8))
def test_every_mean_of_finite_client_values_is_finite_and_between_them(values: list[float]) -> None:
    row = round_row(1, 1, {i: {"irl/reward_gap": v} for i, v in enumerate(values)})
    add_evaluations(row, {i: {"eval/true_return": v} for i, v in enumerate(values)})
    for key in ("irl/reward_gap_mean", "true_return_mean"):
        m = row[key]
        assert math.isfinite(m)
        lo, hi = min(values), max(values)
        assert lo - abs(lo) * 1e-12 <= m <= hi + abs(hi) * 1e-12
    strict(finite_json(row, "row"))
