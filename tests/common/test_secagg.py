"""Secure aggregation's core (common/secagg_maths.py, common/secagg.py): fixed point, PRG,
Shamir, and whole rounds in memory: the server's result is the survivors' sum, with dropouts
after masking, a sparse neighbour graph, and hostile shares and inputs refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from fmlirl.common.aggregation import aggregate
from fmlirl.common.secagg import PrivacyConfig, SecAggClient, SecAggServer, run_in_memory, secure_mean
from fmlirl.common.secagg_maths import (
    FixedPoint,
    KeyPair,
    SecAggError,
    mask,
    neighbours,
    pair_seed,
    prg,
    reconstruct,
    share,
)
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.config import RunSettings
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import build_learners, simulate
from fmlirl.irl.learner import run_local_steps
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.server.settings import ServerSettings

CTX = b"run-1|round-7"


def test_fixed_point_sums_exactly_and_knows_its_capacity() -> None:
    fp = FixedPoint(clip=4.0, frac_bits=20)
    rng = np.random.default_rng(0)
    xs = [rng.normal(size=50) for _ in range(5)]
    ws = [1, 3, 2, 5, 1]
    total = np.zeros(50, dtype=np.uint64)
    for x, w in zip(xs, ws, strict=True):
        total += fp.encode(x, w)
    want = sum(w * np.clip(x, -4, 4) for x, w in zip(xs, ws, strict=True))
    assert np.abs(fp.decode(total) - want).max() <= sum(ws) * fp.resolution / 2
    assert fp.capacity() == ((1 << 63) - 1) // (4 * (1 << 20))
    fp.check(fp.capacity())
    with pytest.raises(SecAggError, match="overflow"):
        fp.check(fp.capacity() + 1)
    with pytest.raises(SecAggError):
        fp.encode(np.array([np.nan]))
    with pytest.raises(SecAggError):
        fp.encode(np.zeros(3), weight=0)
    assert fp.decode(fp.encode(np.array([-100.0, 100.0]))).tolist() == [-4.0, 4.0]


def test_prg_is_deterministic_per_seed_and_uniform_looking() -> None:
    s = b"\x01" * 32
    assert np.array_equal(prg(s, 1000), prg(s, 1000))
    assert np.array_equal(prg(s, 10), prg(s, 1000)[:10])
    assert not np.array_equal(prg(s, 10), prg(b"\x02" * 32, 10))
    bits = np.unpackbits(prg(s, 4096).view(np.uint8))
    assert abs(bits.mean() - 0.5) < 0.01
    with pytest.raises(SecAggError):
        prg(b"short", 4)


def test_pair_seeds_agree_and_masks_cancel() -> None:
    a, b = KeyPair.generate(), KeyPair.generate()
    assert pair_seed(a, b.public, CTX, 1, 2) == pair_seed(b, a.public, CTX, 2, 1)
    assert pair_seed(a, b.public, CTX, 1, 2) != pair_seed(a, b.public, b"other", 1, 2)
    x1, x2 = np.arange(8, dtype=np.uint64), np.arange(8, dtype=np.uint64) * 3
    s = pair_seed(a, b.public, CTX, 1, 2)
    b1, b2 = b"\x05" * 32, b"\x06" * 32
    y1, y2 = mask(x1, 1, b1, {2: s}), mask(x2, 2, b2, {1: s})
    assert np.array_equal(y1 + y2 - prg(b1, 8) - prg(b2, 8), x1 + x2)


def test_shamir_threshold() -> None:
    secret = bytes(range(32))
    sh = share(secret, [1, 2, 3, 4, 5], 3)
    assert reconstruct({k: sh[k] for k in (1, 3, 5)}, 3) == secret
    assert reconstruct({k: sh[k] for k in (2, 4, 5)}, 3) == secret
    with pytest.raises(SecAggError, match="3 needed"):
        reconstruct({k: sh[k] for k in (1, 2)}, 3)
    # A share off by a large amount reconstructs no 32-byte secret; a small change can (here the
    # Lagrange weight of share 3 is 1): the share tags checked by the server are what catch it.
    with pytest.raises(SecAggError, match="forged"):
        reconstruct({1: sh[1], 2: sh[2], 3: sh[3] + (1 << 400)}, 3)
    assert reconstruct({1: sh[1], 2: sh[2], 3: sh[3] + 1}, 3) != secret


def run_round(xs: dict[int, np.ndarray], threshold: int, k: int | None = None,
              drop_after_shares: set[int] | None = None,
              drop_after_input: set[int] | None = None) -> tuple[np.ndarray, list[int]]:
    """A whole round in memory; returns the server's result and the survivors."""
    return run_in_memory(xs, CTX, threshold, k, drop_after_shares or set(),
                         drop_after_input or set())


def test_round_sums_exactly() -> None:
    rng = np.random.default_rng(1)
    xs = {i: rng.integers(0, 2**63, size=32, dtype=np.uint64) for i in range(1, 6)}
    total, alive = run_round(xs, threshold=3)
    assert alive == [1, 2, 3, 4, 5]
    assert np.array_equal(total, sum(xs.values(), np.zeros(32, dtype=np.uint64)))


@pytest.mark.parametrize("k", [None, 6])
def test_round_survives_clients_dropped_after_masking_shares(k: int | None) -> None:
    """10 clients, 3 drop after sending their shares (their pairwise masks are in the others'
    inputs): the result is the 7 survivors' sum, exactly. With k = 6 (SecAgg+'s sparse graph:
    each client's 7 holders keep at least 4 alive) too; k = 4 with these drops can leave a
    client fewer holders than the threshold, and the round says so."""
    rng = np.random.default_rng(2)
    xs = {i: rng.integers(0, 2**40, size=16, dtype=np.uint64) for i in range(1, 11)}
    total, alive = run_round(xs, threshold=4 if k else 6, k=k, drop_after_shares={2, 5, 9})
    assert alive == [1, 3, 4, 6, 7, 8, 10]
    assert np.array_equal(total, sum((xs[i] for i in alive), np.zeros(16, dtype=np.uint64)))
    if k:
        graph = neighbours(list(xs), 4, CTX)
        worst = next(i for i in xs if len({*graph[i], i} - {2, 5, 9}) < 4) if any(
            len({*graph[i], i} - {2, 5, 9}) < 4 for i in xs) else None
        if worst is not None:
            with pytest.raises(SecAggError, match="cannot be unmasked"):
                run_round(xs, threshold=4, k=4, drop_after_shares={2, 5, 9})


def test_round_survives_survivors_that_do_not_reveal_above_the_threshold() -> None:
    rng = np.random.default_rng(3)
    xs = {i: rng.integers(0, 2**40, size=8, dtype=np.uint64) for i in range(1, 8)}
    total, alive = run_round(xs, threshold=4, drop_after_input={1, 2})
    assert np.array_equal(total, sum((xs[i] for i in alive), np.zeros(8, dtype=np.uint64)))
    with pytest.raises(SecAggError, match="needed"):
        run_round(xs, threshold=6, drop_after_input={1, 2})


def test_sparse_graph_is_symmetric_and_regular() -> None:
    g = neighbours(list(range(1, 101)), 8, CTX)
    assert all(len(v) == 8 for v in g.values())
    assert all(i in g[j] for i, v in g.items() for j in v)
    assert neighbours([1, 2, 3], 8, CTX) == {1: [2, 3], 2: [1, 3], 3: [1, 2]}


def hostile_setup() -> tuple[SecAggServer, dict[int, SecAggClient], dict[int, np.ndarray]]:
    """5 clients, threshold 3, through round 1 (every client's shares at the server)."""
    xs = {i: np.full(4, i, dtype=np.uint64) for i in range(1, 6)}
    server = SecAggServer(CTX, 3)
    clients = {i: SecAggClient(i, CTX, 3) for i in xs}
    for c in clients.values():
        server.add_advert(c.advert())
    graph = server.neighbours()
    for i, c in clients.items():
        server.add_shares(c.make_shares(server.adverts, graph[i]))
    return server, clients, xs


def test_hostile_inputs_are_refused_and_the_round_stays_correct() -> None:
    server, clients, xs = hostile_setup()
    with pytest.raises(SecAggError, match="twice"):  # a replayed round-1 message
        server.add_shares(server.shares[1])
    with pytest.raises(SecAggError, match="already made"):
        clients[1].make_shares(server.adverts, server.graph[1])
    ys = {i: c.masked_input(xs[i], server.ciphertexts_for(i)) for i, c in clients.items()}
    with pytest.raises(SecAggError, match="words"):
        server.add_input(1, ys[1])
        server.add_input(2, ys[2][:3])  # a masked vector of the wrong length
    with pytest.raises(SecAggError, match="flat uint64"):
        server.add_input(3, ys[3].astype(np.int64))
    with pytest.raises(SecAggError, match="no shares"):
        server.add_input(99, ys[3])
    for i in (2, 3, 4, 5):
        server.add_input(i, ys[i])
    alive = server.survivors()
    r1 = clients[1].reveal(alive)
    # A forged share (one value changed) and a share replayed from another round are refused.
    forged = type(r1)(1, {**r1.b_shares, 2: r1.b_shares[2] + 1}, r1.s_shares)
    with pytest.raises(SecAggError, match="published tag"):
        server.add_reveal(forged)
    other = SecAggClient(1, b"run-1|round-6", 3)
    with pytest.raises(SecAggError, match="published tag"):
        server.add_reveal(type(r1)(1, {2: share(other.b, [1, 2, 3], 3)[1]}, {}))
    with pytest.raises(SecAggError, match="already revealed"):
        clients[1].reveal(alive)
    server.add_reveal(r1)
    with pytest.raises(SecAggError, match="twice"):
        server.add_reveal(r1)
    for i in (2, 3):
        server.add_reveal(clients[i].reveal(alive))
    assert np.array_equal(server.result(), sum(xs.values(), np.zeros(4, dtype=np.uint64)))


def test_a_client_that_sends_shares_but_no_input_is_unmasked_around() -> None:
    server, clients, xs = hostile_setup()
    for i in (1, 2, 3, 4):  # client 5 shared its keys, then sent nothing
        server.add_input(i, clients[i].masked_input(xs[i], server.ciphertexts_for(i)))
    alive = server.survivors()
    # Asking for b AND s of one client is refused client-side by construction (a reveal has
    # b-shares of survivors only); the server refuses a reveal that mixes them.
    r = clients[1].reveal(alive)
    assert 5 in r.s_shares and 5 not in r.b_shares
    bad = type(r)(1, {**r.b_shares, 5: r.s_shares[5]}, r.s_shares)
    with pytest.raises(SecAggError, match=r"both shares|survivors"):
        server.add_reveal(bad)
    server.add_reveal(r)
    for i in (2, 3):
        server.add_reveal(clients[i].reveal(alive))
    assert np.array_equal(server.result(), sum((xs[i] for i in alive), np.zeros(4, dtype=np.uint64)))
    # Too few survivors to reach the threshold: the client refuses to reveal anything.
    with pytest.raises(SecAggError, match="below the threshold"):
        SecAggClient(7, CTX, 3).reveal([1, 2])


def test_shares_from_another_round_or_sender_do_not_decrypt() -> None:
    server, clients, xs = hostile_setup()
    other, _, _ = hostile_setup()  # another round (fresh keys, same context)
    cts = server.ciphertexts_for(1)
    with pytest.raises(SecAggError, match="do not decrypt"):
        clients[1].masked_input(xs[1], {2: other.ciphertexts_for(1)[2]})
    with pytest.raises(SecAggError, match="do not decrypt"):  # 3's shares presented as 2's
        clients[1].masked_input(xs[1], {2: cts[3]})
    with pytest.raises(SecAggError, match="not a neighbour"):
        clients[1].masked_input(xs[1], {42: cts[2]})


# ---------------------------------------------------------------------------------------------
# In fml simulate.

def test_simulate_with_secure_aggregation_equals_the_plain_mean() -> None:
    """The gridworld, 3 clients, weights by demonstration count: every round's aggregate goes
    through masked fixed-point sums, and the run ends where the plain mean's does, to the
    encoding's resolution (2^-24 a coordinate a round)."""
    shards = [load_shard(p, space_spec(GRIDWORLD_ID)) for p in bundled_shards(GRIDWORLD_ID)]
    base = {"env": GRIDWORLD_ID, "rounds": 4, "local_steps": 2, "weighting": "demos"}
    runs = {}
    for on in (False, True):
        settings = RunSettings.model_validate({**base, "privacy": {"secure_aggregation": on}})
        summary, _ = simulate(settings, shards, progress=False)
        runs[on] = summary["true_return_per_client"]
    assert runs[True] == pytest.approx(runs[False], abs=1e-6)
    # The aggregate itself, one round: secure_mean against aggregate, with a reference (the
    # deltas coded) and without (the values).

    learners = build_learners(RunSettings.model_validate(base), shards)
    reference = learners[0].get_groups(["reward", "critic"])
    for lr in learners:
        run_local_steps(lr, 2)
    updates = [lr.get_groups(["reward", "critic"]) for lr in learners]
    assert not torch.equal(updates[0]["reward"]["theta"], updates[2]["reward"]["theta"])
    plain = aggregate(updates, [1.0, 2.0, 3.0], ["reward", "critic"])
    for ref in (None, reference):
        masked = secure_mean(updates, [1, 2, 3], ["reward", "critic"], ref, PrivacyConfig(), CTX)
        for g in plain:
            for n in plain[g]:
                assert float((plain[g][n] - masked[g][n]).abs().max()) <= 2 ** -24


def test_secure_aggregation_settings_refuse_what_needs_single_updates() -> None:


    with pytest.raises(ValidationError, match=r"robust.critic = median"):
        RunSettings.model_validate({"privacy": {"secure_aggregation": True},
                                    "robust": {"critic": "median"}})
    with pytest.raises(ValidationError, match=r"robust.clip_factor"):
        RunSettings.model_validate({"privacy": {"secure_aggregation": True},
                                    "robust": {"clip_factor": 2.0}})
    with pytest.raises(ValidationError, match=r"compression"):
        RunSettings.model_validate({"privacy": {"secure_aggregation": True},
                                    "compression": {"critic": "int8"}})
    RunSettings.model_validate({"privacy": {"secure_aggregation": True},
                                "robust": {"clip_norm": 5.0}})


def test_secure_mean_refuses_a_coordinate_beyond_its_clip() -> None:
    ups = [{"g": {"w": torch.full((3,), v)}} for v in (1.0, 2000.0)]
    with pytest.raises(SecAggError, match=r"beyond privacy.secagg_clip"):
        secure_mean(ups, [1, 1], ["g"], None, PrivacyConfig(), CTX)
    with pytest.raises(SecAggError, match="integer weights"):
        secure_mean(ups[:1] * 2, [0.5, 0.5], ["g"], None, PrivacyConfig(), CTX)


def test_the_server_needs_two_clients_for_secure_aggregation(tmp_path: Path) -> None:


    for bad in ({"min_clients": 1}, {"min_clients": 3, "clients_per_round": 1}):
        with pytest.raises(ValidationError, match="at least 2 clients"):
            ServerSettings.model_validate({"privacy": {"secure_aggregation": True},
                                           "run_dir": str(tmp_path), **bad})
    ServerSettings.model_validate({"privacy": {"secure_aggregation": True}, "min_clients": 2})
