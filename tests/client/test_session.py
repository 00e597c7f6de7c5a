"""The client's side of a round: what it drops before sending, and heartbeats during long steps."""

from __future__ import annotations

import time

from fmlirl.client.session import Pacemaker, RejoinError, finite_metrics


def test_client_drops_non_finite_metrics_before_sending() -> None:
    assert finite_metrics({"a": 1.0, "b": float("inf"), "c": float("nan")}) == {"a": 1.0}


def test_pacemaker_heartbeats_during_a_long_local_step() -> None:
    class FakeSession:
        def __init__(self) -> None:
            self.beats: list[tuple[int, int, int, int]] = []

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
