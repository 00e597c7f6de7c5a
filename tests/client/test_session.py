"""The client's side of a round: what it drops before sending, and heartbeats during long steps."""

from __future__ import annotations

import time

import grpc
import pytest
import torch

from fmlirl.client.session import (
    Backoff,
    ClientError,
    Pacemaker,
    RejoinError,
    Session,
    finite_metrics,
)
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.proto.v1 import federation_pb2 as pb


def test_client_drops_non_finite_metrics_before_sending() -> None:
    assert finite_metrics({"a": 1.0, "b": float("inf"), "c": float("nan")}) == {"a": 1.0}


def test_pacemaker_heartbeats_during_a_long_local_step() -> None:
    class FakeSession:
        def __init__(self) -> None:
            self.beats: list[tuple[int, int, int, int]] = []
            self.last_answer = 0.0  # never answered: every beat fails or is not counted

        def heartbeat(self, round_: int, k: int, steps: int, env_steps: int,
                      give_up_s: float | None = None) -> None:
            self.beats.append((round_, k, steps, env_steps))
            if len(self.beats) == 2:
                raise RejoinError("a failed beat is only logged")

    fake = FakeSession()
    with Pacemaker(fake, 7, 3, 0.05) as pace:  # type: ignore[arg-type]
        pace.progress = (1, 500)
        time.sleep(0.4)  # one "local step" much longer than the interval
    n = len(fake.beats)
    assert n >= 4 and all(b[0] == 7 and b[2] == 3 for b in fake.beats)
    assert fake.beats[-1][1:] == (1, 3, 500)
    time.sleep(0.2)
    assert len(fake.beats) == n  # stopped with the block


class _AnsweredSession:
    """Heartbeats answered at once; ``last_answer`` as a real Session keeps it."""

    def __init__(self) -> None:
        self.beats: list[tuple[int, int]] = []
        self.last_answer = time.monotonic()

    def heartbeat(self, round_: int, k: int, steps: int, env_steps: int,
                  give_up_s: float | None = None) -> None:
        self.beats.append((round_, k))
        self.last_answer = time.monotonic()


def test_pacemaker_beats_only_after_an_interval_without_an_answered_call() -> None:
    fake = _AnsweredSession()
    with Pacemaker(fake, 2, 5, 0.3) as pace:  # type: ignore[arg-type]
        end = time.monotonic() + 0.6
        while time.monotonic() < end:  # other calls (progress beats, pushes) keep answering
            fake.last_answer = time.monotonic()
            time.sleep(0.01)
        assert fake.beats == []
        pace.progress = (3, 900)
        time.sleep(1.05)  # silent: about three beats, an interval apart, with the progress
    assert 2 <= len(fake.beats) <= 4 and set(fake.beats) == {(2, 3)}


def test_training_reports_progress_after_every_local_step_but_the_last() -> None:
    from fmlirl.client.session import _train

    class Learner:
        env_steps = 0

        def local_step(self) -> dict[str, float]:
            self.env_steps += 10
            return {"irl/reward_gap": 1.0}

    class Fake(_AnsweredSession):
        join_reply = pb.JoinReply(heartbeat_interval_s=60)
        client_id = "c"

    fake = Fake()
    assert _train(fake, Learner(), 4, 3) == {"irl/reward_gap": 1.0}  # type: ignore[arg-type]
    assert fake.beats == [(4, 1), (4, 2)]  # step 3's report is the push that follows


class _FakeStub:
    """Answers Join with the reply given; records pushed chunks."""

    def __init__(self, reply: object) -> None:
        self.reply = reply
        self.pushed: list[object] = []

    def Join(self, req: object, timeout: float, metadata: object) -> object:  # noqa: N802
        return self.reply

    def PushUpdate(self, msg: object, metadata: object, timeout: float) -> object:  # noqa: N802
        self.pushed.append(msg)
        raise AssertionError("nothing should be pushed")


def _session(reply: object) -> tuple[Session, _FakeStub]:
    space = space_spec(GRIDWORLD_ID)
    shard = load_shard(bundled_shards(GRIDWORLD_ID)[0], space)
    s = Session("127.0.0.1:9", "c0", shard, space)
    stub = _FakeStub(reply)
    s.stub = stub  # type: ignore[assignment]
    return s, stub


def test_client_refuses_a_compression_setting_it_does_not_know() -> None:
    s, _ = _session(pb.JoinReply(accepted=True, session_id="x",
                                 compression_json='{"critic": "int4"}'))
    with pytest.raises(ClientError, match=r"compression setting.*int4"):
        s.join()
    s.close()


def test_client_stops_on_an_update_its_codec_cannot_carry() -> None:
    s, stub = _session(pb.JoinReply(accepted=True, session_id="x",
                                    compression_json='{"critic": "float16"}'))
    s.join()
    groups = {"critic": {"q": torch.full((4,), 1e6)}}
    with pytest.raises(ClientError, match=r"round 3.*float16's range"):
        s.push(3, groups, {}, 1, reference=None)
    assert stub.pushed == []
    s.close()


class _Rpc(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode) -> None:
        self._code = code

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._code.name


def test_calls_the_server_ended_are_retried_and_refusals_are_not() -> None:
    s, _ = _session(pb.JoinReply())
    s.backoff = Backoff(base_s=0.001, cap_s=0.001, give_up_s=5)
    for code in (grpc.StatusCode.CANCELLED, grpc.StatusCode.UNAVAILABLE,
                 grpc.StatusCode.RESOURCE_EXHAUSTED):
        failures = [code, code]

        def flaky(failures: list[grpc.StatusCode] = failures) -> str:
            if failures:
                raise _Rpc(failures.pop())
            return "ok"

        assert s.call(flaky) == "ok" and not failures

    def refused() -> str:
        raise _Rpc(grpc.StatusCode.INVALID_ARGUMENT)

    with pytest.raises(grpc.RpcError):
        s.call(refused)
    s.close()


@pytest.mark.parametrize("env_id", [GRIDWORLD_ID, "Pendulum-v1"])
def test_what_a_client_reports_is_what_docs_privacy_lists(env_id: str) -> None:
    """docs/privacy.md: evaluations leave a client as eval/* metrics (and final/* after the last
    round), training means as irl/* and sac/* (the latter checked over the network in
    test_network_equivalence.check_wire_record), the join as its declared fields."""
    from fmlirl.irl.config import LearnerConfig
    from fmlirl.irl.factory import federated_learner
    from fmlirl.irl.learner import run_local_steps

    space = space_spec(env_id)
    shard = load_shard(bundled_shards(env_id)[0], space)
    config = LearnerConfig.model_validate({"irl": {"eval_episodes": 1, "env_steps": 50,
                                                   "agent_trajectories": 1},
                                           "sac": {"hidden": (8, 8), "start_steps": 10}})
    learner = federated_learner(env_id, [shard], config, 0, 0)
    assert learner.evaluate() and all(k.startswith("eval/") for k in learner.evaluate())
    means = run_local_steps(learner, 1)
    assert means and all(k.startswith(("irl/", "sac/")) for k in means)
    assert set(pb.JoinRequest.DESCRIPTOR.fields_by_name) == {
        "client_id", "protocol_version", "shard_size", "env_id", "space", "credentials",
        "metadata", "requested_index", "expert_return"}
