"""Network faults between real hosts: fml-server and fml-clients in Linux network namespaces.

Topology (``Lab``, ``tests/server/conftest.py``): a router namespace ``fmlnt-<tag>-rt`` with one
veth link per host; the server runs in host namespace ``fmlnt-<tag>-srv`` (10.77.0.2, port
50051), client ``i`` in its own ``fmlnt-<tag>-c{i+1}`` (10.77.{i+1}.2), each with a default route
via the router, so every client reaches the server across the router as a separate machine on its own network
would. The tag is unique per test; the namespaces are deleted, with every process in them, when
the test ends, pass or fail (the fixture checks that ``ip netns list`` holds none of them).

What is real and what is emulated:

* kernel-level, on real packets:
  - *cut* = the router's end of a client's veth set down: the client loses carrier, what it
    sends goes nowhere, and the router answers the server's packets for it with ICMP network
    unreachable (a router whose link to that site died);
  - *blackhole* = ``ip rule from/to HOST blackhole`` in the router: silent drop, links up;
  - *unreachable* = ``ip rule from HOST unreachable``: the router answers the client's packets
    with ICMP host unreachable, so its new connections fail at once;
  - *reset* = ``ss -K`` (kernel SOCK_DESTROY) of the server's TCP sockets to a host: RSTs.
* emulated in userspace, by a TCP relay in the router namespace that the client dials instead of
  the server: a *fixed latency* per direction, because this kernel has no ``sch_netem``
  (``CONFIG_NET_SCH_NETEM`` is not set, no modules to load: ``tc qdisc add ... netem`` fails with
  "Specified qdisc kind is unknown"), there is no iptables/nft userspace, and the built-in
  tbf/htb qdiscs only limit rate; and a *lost reply* (a PushUpdate is delivered, its answer
  swallowed and the connection reset), because no qdisc or rule can pick out one message.

Scenarios: (a)+(c) in one run: a cut client and a blackholed one miss rounds that close at their
deadline, are not selected once silent for liveness_timeout_s, and are selected and counted again
after the fault; a client behind a fixed latency stays selected throughout. (b) short faults
within the deadline (a lost PushUpdate answer, a 2 s cut during WaitRound, a reset during
training): retries succeed, no round misses an update, none is counted twice (same nonce). (d) the
server unreachable for longer than --give-up-s: exit status 1 and one error line. And a client
cut while it waits in WaitRound is back within seconds of the restore (it was ~30 s after the cut
with 30 s client keepalive pings and gRPC's 120 s reconnect backoff cap; now 10 s pings, a 5 s
cap).

Skipped, with the reason, where namespaces cannot be made (not root, no iproute2, no veth).
Timings in the assertions have generous margins; synchronisation is by polling the server's
logs, state.json, metrics.jsonl and ``ss``, never by sleeping (the 2 s cut is a fault's length).
"""

from __future__ import annotations

import itertools
import json
import subprocess
import time
from collections.abc import Callable
from datetime import datetime
from typing import TYPE_CHECKING, Any

import pytest

from fmlirl.client.session import Backoff
from fmlirl.common.grpc_options import KEEPALIVE_TIMEOUT_MS, RECONNECT_BACKOFF_MS

if TYPE_CHECKING:
    from tests.server.conftest import Net

Wait = Callable[[Callable[[], Any], float, str], Any]
RELAY_PORT = 40000
RPC_TIMEOUT_S = 30.0
"""Session.rpc_timeout_s: the deadline of a Join, Heartbeat or PushUpdate attempt."""
PUSH_BYTES = 2000
"""A gridworld update (2.7 kB of groups) is larger than any other request a client sends."""

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]


def ts(event: dict[str, Any]) -> float:
    return datetime.fromisoformat(event["timestamp"].replace("Z", "+00:00")).timestamp()


def by_round(events: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    return {int(e["round"]): e for e in events}


# ---------------------------------------------------------------------------------------------
# (a) + (c) One run, three clients on three different paths:
#   client 0: fixed latency (emulated, relay) for the whole run: slow but never silent, so it is
#             selected and counted in every round; it also paces the rounds so that the run is
#             still going when the others come back;
#   client 1: kernel blackhole (silent drop both ways); when lifted, the server's connections to
#             it are reset (see test_client_cut_while_waiting_is_back_soon_after_restore for why);
#   client 2: kernel cut (link down), then restored: it must find its own way back.
# Both faults start together while both train a round and last until the server stops selecting
# them: the rounds meanwhile close at their deadline without them; later ones select only
# client 0; after the faults end both are selected and counted again, and the run finishes.

def check_delayed_client(net: Net, rows: dict[int, dict[str, Any]], delay_s: float,
                         until: float) -> float:
    """Client 0 (delayed until ``until``) was selected and counted in every round after it joined;
    returns its median heartbeat round trip (server-side spacing of consecutive heartbeats)."""
    opened = by_round(net.opened())
    first = min(r for r, e in opened.items() if 0 in e["selected"])
    for r in range(first, max(rows) + 1):
        assert 0 in opened[r]["selected"] and 0 not in rows[r]["missing"], rows[r]
    hb = [ts(e) for e in net.heartbeats("client0") if e["eval_round"] == 0 and ts(e) < until]
    gaps = sorted(b - a for a, b in itertools.pairwise(hb) if 0 < b - a < 1.0)
    median = gaps[len(gaps) // 2]
    assert median >= 2 * delay_s * 0.9, median
    return median


def test_cut_and_blackholed_clients_miss_rounds_then_rejoin(net: Net, wait_for: Wait) -> None:
    deadline, liveness, delay_s, rounds = 3.0, 7.0, 0.02, 40
    server = net.server(["--rounds", str(rounds), "--local-steps", "30", "--min-clients", "1",
                         "--round-deadline-s", str(deadline), "--liveness-timeout-s", str(liveness),
                         "--heartbeat-interval-s", "2", "--final-grace-s", "10"])
    relay = net.lab.relay(1, RELAY_PORT, (net.server_ip, net.port))
    relay.delay_s = delay_s
    clients = [net.client(0, target=f"{net.router_ip(1)}:{RELAY_PORT}"), net.client(1), net.client(2)]

    def both_training() -> int | None:
        opened = by_round(net.opened())
        r1 = {e["round"] for e in net.heartbeats("client1")}
        return next((e["round"] for e in net.heartbeats("client2") if e["round"] >= 2
                     and e["round"] in r1 and opened.get(e["round"], {}).get("selected") == [0, 1, 2]),
                    None)

    r_fault = wait_for(both_training, 60, "clients 1 and 2 training the same round")
    net.lab.blackhole(2)
    net.lab.cut(3)
    t_fault = time.time()
    excluded = wait_for(lambda: next((e for e in net.opened() if ts(e) > t_fault
                                      and e["selected"] == [0]), None), 40, "a round of client 0 alone")
    net.lab.blackhole(2, on=False)
    net.lab.reset(2)
    net.lab.restore(3)
    t_back = time.time()
    def counted_again(i: int) -> Callable[[], dict[str, Any] | None]:
        return lambda: next((e for e in net.counted(i) if ts(e) > t_back), None)

    back = {i: wait_for(counted_again(i), 50, f"client {i} counted again") for i in (1, 2)}
    relay.delay_s, t_fast = 0.0, time.time()  # the rest of the run at full speed
    codes = net.wait_all([*clients, server], 60)
    assert codes == [0, 0, 0, 0], net.dump()

    rows = {r["round"]: r for r in net.rows()}
    assert sorted(rows) == list(range(1, rounds + 1))
    opened = by_round(net.opened())
    # The rounds open when the faults began (unless its update got out just before), and those
    # opened before a client was silent for liveness_timeout_s, select it and close at their
    # deadline without it.
    assert rows[r_fault]["missing"]
    missed = [r for r, row in rows.items() if row["missing"]]
    assert all(any(i in rows[r]["missing"] for r in missed if r <= r_fault + 1) for i in (1, 2))
    for r in missed:
        assert set(rows[r]["missing"]) <= {1, 2}, rows[r]
        assert deadline - 0.1 <= rows[r]["round_seconds"] <= deadline + 2.5, rows[r]
    report = []
    for i in (1, 2):
        last = max(ts(e) for e in net.heartbeats(f"client{i}") if ts(e) < t_fault)
        excl = next(e for e in net.opened() if ts(e) > t_fault and i not in e["selected"])
        # Not selected once silent for longer than liveness_timeout_s, and not before.
        assert last + liveness - 0.3 <= ts(excl) <= t_fault + liveness + deadline + 2.5
        assert all(i in e["selected"] for e in opened.values() if last < ts(e) < last + liveness - 0.3)
        assert all(i not in opened[r]["selected"] for r in opened if ts(excl) <= ts(opened[r]) < t_back)
        r_back = int(back[i]["round"])
        assert i in opened[r_back]["selected"] and any(c["client"] == i for c in rows[r_back]["clients"])
        report.append(f"client {i}: missed {[r for r in missed if i in rows[r]['missing']]}, not selected "
                      f"from round {excl['round']} ({ts(excl) - last:.2f} s after its last heartbeat), "
                      f"counted again in round {r_back}, {ts(back[i]) - t_back:.2f} s after the fault "
                      f"ended")
    # Client 0 carried on alone meanwhile.
    alone = [r for r, e in opened.items() if ts(excluded) <= ts(e) < t_back]
    assert alone and all(rows[r]["updates"] == 1 and rows[r]["missing"] == [] for r in alone)
    # Reset when the blackhole lifted, client 1 is back at once; client 2, cut, must notice by
    # itself: within the RPC deadline of the call it had in flight, plus a backoff step.
    assert ts(back[1]) - t_back < 10
    assert ts(back[2]) - t_fault < RPC_TIMEOUT_S + 5 + 5
    assert '"retry"' in net.log("client2", tail=None)
    summary = json.loads((net.run_dir / "summary.json").read_text())
    assert summary["missing_updates"] == sum(len(r["missing"]) for r in rows.values())
    assert summary["rounds_completed"] == rounds
    rtt = check_delayed_client(net, rows, delay_s, t_fast)
    print(f"\n(a+c) faults from round {r_fault} for {t_back - t_fault:.2f} s; rounds {missed} closed "
          f"after {[round(rows[r]['round_seconds'], 2) for r in missed]} s (deadline {deadline}, "
          f"liveness {liveness}); " + "; ".join(report) + f"; delayed client 0: heartbeat every "
          f"{rtt * 1000:.0f} ms (latency {delay_s * 1000:.0f} ms each way), never missing")


# ---------------------------------------------------------------------------------------------
# (b) Short faults within the deadline: retries succeed, nothing is missing or counted twice.

def test_short_faults_retried_nothing_missing_nothing_counted_twice(net: Net, wait_for: Wait) -> None:
    deadline, rounds, cut_s = 10.0, 5, 2.0
    server = net.server(["--rounds", str(rounds), "--local-steps", "30", "--min-clients", "3",
                         "--round-deadline-s", str(deadline), "--liveness-timeout-s", "30",
                         "--final-grace-s", "10"])
    relay = net.lab.relay(3, RELAY_PORT, (net.server_ip, net.port))
    # 1. Emulated: client 2's first update (round 1) is delivered, the answer lost, the
    #    connection reset.
    relay.trap_next_push(PUSH_BYTES)
    clients = [net.client(0), net.client(1), net.client(2, target=f"{net.router_ip(3)}:{RELAY_PORT}")]
    # 2. Kernel cut of client 1 for 2 s right after its round-2 update was counted: it is then
    #    in WaitRound (the long poll for round 3), or already training round 3.
    wait_for(lambda: any(e["round"] == 2 for e in net.counted(1)), 60, "client 1's round 2 update")
    net.lab.cut(2)
    state = net.state()
    t_cut, done_at_cut = time.time(), state.round_done if state is not None else 0
    wait_for(lambda: time.time() >= t_cut + cut_s, cut_s + 1, "the end of the cut")
    net.lab.restore(2)
    t_restore = time.time()
    # 3. Kernel reset (RST) of client 0's connections from round 3 on. A reset between two calls
    #    is invisible to the client (gRPC reconnects on the next call), so it is repeated until
    #    one meets a call in flight (a heartbeat, the push, the long poll) and the client logs it.
    wait_for(lambda: any(e["round"] == 3 for e in net.heartbeats("client0")), 30, "client 0 in round 3")
    reset_outs: list[str] = []
    reset_end = time.monotonic() + 30
    while ('"code": "UNAVAILABLE"' not in net.log("client0", tail=None)
           and clients[0].poll() is None and time.monotonic() < reset_end):
        reset_outs.append(net.lab.reset(1))
        time.sleep(0.3)
    codes = net.wait_all([*clients, server], 60)
    assert codes == [0, 0, 0, 0], net.dump()

    rows = net.rows()
    assert [r["round"] for r in rows] == list(range(1, rounds + 1))
    for row in rows:
        assert row["missing"] == [] and row["updates"] == 3, row
        assert row["round_seconds"] < deadline - 1, row
    counted = net.events("server", "update counted")
    assert sorted((e["round"], e["index"]) for e in counted) == [(r, i) for r in range(1, rounds + 1)
                                                                 for i in range(3)]
    final = net.state()
    assert final is not None
    nonces = final.nonces
    assert len(nonces) == len(set(nonces)) == 3 * rounds
    # The cut: client 1 stalled and then went on within the same round.
    after = [ts(e) for e in net.heartbeats("client1") if ts(e) > t_cut]
    stall = after[0] - t_restore
    assert stall < deadline - cut_s
    # The reset: client 0 saw UNAVAILABLE, retried, and carried on.
    assert any("10.77.1.2" in out for out in reset_outs), reset_outs
    assert '"code": "UNAVAILABLE"' in net.log("client0", tail=None)
    # The lost answer: client 2 sent the same nonce again on a new connection; counted once.
    assert len(relay.sprung) == 1
    sent = relay.sent_by_client()
    again = [n for n in nonces if sum(n.encode() in b for b in sent) >= 2]
    assert len(again) == 1, (again, len(sent))
    r_lost = next(e["round"] for e in net.counted(2))
    assert r_lost == 1 and again[0].encode() in sent[0]
    assert '"code": "UNAVAILABLE"' in net.log("client2", tail=None)
    print(f"\n(b) cut of client 1 for {t_restore - t_cut:.2f} s while "
          f"{'in WaitRound (round 2 open)' if done_at_cut < 2 else 'training round 3'}: next "
          f"heartbeat {stall:.2f} s after the restore; reset of client 0 retried ({len(reset_outs)} "
          f"resets until one met a call); client 2's lost "
          f"round-{r_lost} push answer retried with the same nonce over {len(sent)} relay "
          f"connections, counted once; "
          f"round_seconds {[round(r['round_seconds'], 2) for r in rows]}")


# ---------------------------------------------------------------------------------------------
# (d) The server unreachable for longer than --give-up-s: the client exits 1 with one line.
#   client 0: the router answers ICMP host unreachable to its packets (new connections fail at
#             once) and its open connection is reset;
#   client 1: its path is blackholed: silence, the Heartbeat in flight fails only at the client's
#             TCP_USER_TIMEOUT (gRPC sets it to the keepalive timeout, 10 s), so it exits after
#             max(--give-up-s, 10 s).

def check_one_line(err: str) -> str:
    errors = [line for line in err.splitlines() if line.startswith("fml-client: error:")]
    assert len(errors) == 1 and err.rstrip().endswith(errors[0]), err[-2000:]
    assert "Traceback" not in err
    return errors[0]


def test_server_unreachable_clients_exit_1_after_give_up(net: Net, wait_for: Wait) -> None:
    give_up = 4.0
    net.server(["--rounds", "1", "--local-steps", "1000000", "--min-clients", "2",
                "--round-deadline-s", "600"])
    clients = [net.client(i, give_up_s=give_up) for i in (0, 1)]
    wait_for(lambda: net.heartbeats("client0") and net.heartbeats("client1"), 60, "both training")
    net.lab.rule("from", net.host_ip(1), "unreachable")
    net.lab.reset(1)
    net.lab.blackhole(2)
    t0 = time.monotonic()
    took: list[float] = []
    for c in clients:
        try:
            code = c.wait(timeout=max(0.1, t0 + 30 - time.monotonic()))
        except subprocess.TimeoutExpired:
            code = None
        took.append(time.monotonic() - t0)
        assert code == 1, net.dump()
    lines = [check_one_line(net.log(f"client{i}", tail=None)) for i in (0, 1)]
    assert give_up - 0.2 <= took[0] <= give_up + 5 + 3  # + one backoff delay (cap 5 s)
    assert give_up - 0.2 <= took[1] <= max(give_up, KEEPALIVE_TIMEOUT_MS / 1000) + 5 + 3
    # Client 0 retried until the give-up time (its reconnects can wait for SYN retransmissions:
    # the router rate-limits its ICMP errors); client 1's first failure came after it.
    assert '"retry"' in net.log("client0", tail=None)
    print(f"\n(d) --give-up-s {give_up}: unreachable (ICMP + reset) -> exit 1 after {took[0]:.2f} s: "
          f"{lines[0]!r}; blackholed -> exit 1 after {took[1]:.2f} s: {lines[1]!r}")


# ---------------------------------------------------------------------------------------------
# A half-open connection after a cut: the server dropped it, the client was not told.

def tcp_conns(net: Net, on: int, peer: str) -> list[list[str]]:
    """``ss`` rows (State Recv-Q Send-Q Local Peer) of host ``on``'s TCP connections to ``peer``."""
    res = subprocess.run(["ip", "netns", "exec", net.lab.host(on), "ss", "-Htn", "dst", peer],
                         capture_output=True, text=True, timeout=30, check=False)
    return [line.split() for line in res.stdout.splitlines() if line.strip()]


def test_client_cut_while_waiting_is_back_soon_after_restore(net: Net, wait_for: Wait) -> None:
    server = net.server(["--rounds", "1", "--local-steps", "5", "--min-clients", "2",
                         "--round-deadline-s", "120", "--final-grace-s", "5"])
    c0 = net.client(0)
    wait_for(lambda: net.events("server", "join"), 60, "client 0 joined")
    # It is in WaitRound; cut once the server has acknowledged the request (nothing unacknowledged
    # on the client's side, so its own TCP_USER_TIMEOUT cannot fire).
    wait_for(lambda: (c := tcp_conns(net, 1, net.server_ip)) and all(r[2] == "0" for r in c), 10,
             "client 0's long poll acknowledged")
    net.lab.cut(1)
    t_cut = time.time()
    c1 = net.client(1)  # round 1 opens: the server's answer to client 0's long poll is lost
    wait_for(lambda: net.opened(), 60, "round 1 open")
    wait_for(lambda: not tcp_conns(net, 0, net.host_ip(1)), 30, "the server to drop client 0's connection")
    # Usually the client's end is still open here (half-open: the case this test is about). Its
    # own keepalive (a ping every 10 s, 5 s to answer) may have closed it first when its last ping
    # went out just after the cut (seen in fresh-clone CI runs); either way it must be back soon.
    half_open = bool(tcp_conns(net, 1, net.server_ip))
    net.lab.restore(1)
    t_restore = time.time()
    # At worst one of the client's retry delays (full jitter, capped) and then one of its
    # channel's reconnect delays (capped, +-20% jitter) after the restore; the bug was ~18 s.
    # (8 s, the bound before, was missed by 0.03 s in a fresh-clone CI run: closed-first case.)
    bound = Backoff().cap_s + RECONNECT_BACKOFF_MS[1] / 1000 * 1.2
    end = time.monotonic() + bound + 2
    while not (hb := net.heartbeats("client0")) and time.monotonic() < end:
        time.sleep(0.05)
    print(f"\n({'half-open' if half_open else 'closed by the client first'}) cut "
          f"{t_restore - t_cut:.2f} s; client 0 "
          + (f"back {ts(hb[0]) - t_restore:.2f} s after the restore" if hb else
             f"not back {bound + 2:.0f} s after the restore"))
    assert hb and ts(hb[0]) - t_restore <= bound, "client 0 is not back soon after the restore"
    assert net.wait_all([c0, c1, server], 30) == [0, 0, 0], net.dump()
