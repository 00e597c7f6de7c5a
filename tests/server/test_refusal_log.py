"""Refusal log lines are bounded per source: a peer sending junk as fast as it can costs a few
lines per window, and every refusal is still accounted for (logged, or counted in a
``refusals not logged`` line). A source that keeps sending junk goes in the penalty box for a
while (the live test is in test_hostile.py)."""

from __future__ import annotations

import pytest

from fmlirl.server import gate
from fmlirl.server.gate import (
    JUNK_BOX_S,
    JUNK_STRIKES,
    JUNK_WINDOW_S,
    REFUSAL_BURST,
    REFUSAL_SOURCES,
    REFUSAL_WINDOW_S,
    PenaltyBox,
    RefusalLog,
    source_of,
)
from tests.server.conftest import Recorder


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def rec(monkeypatch: pytest.MonkeyPatch) -> Recorder:
    r = Recorder()
    monkeypatch.setattr(gate, "log", r)
    return r


def not_logged(rec: Recorder) -> list[dict[str, object]]:
    return [kw for ev, kw in rec.events if ev == "refusals not logged"]


def test_source_is_the_identity_else_the_host() -> None:
    assert source_of("site3", "ipv4:10.0.0.7:5123") == "site3"
    assert source_of(None, "ipv4:10.0.0.7:5123") == "ipv4:10.0.0.7"
    assert source_of(None, "ipv6:[::1]:40000") == "ipv6:[::1]"
    assert source_of(None, "unix:/tmp/sock") == "unix:/tmp/sock"


def test_burst_logged_rest_counted_and_reported_when_the_window_ends(rec: Recorder) -> None:
    clock = Clock()
    log = RefusalLog(clock)
    for k in range(500):  # one connection after another from the same host
        log.refused(None, f"ipv4:10.0.0.7:{1000 + k}", "INVALID_ARGUMENT", method="PushUpdate",
                    reason="junk")
    log.refused("site1", "ipv4:10.0.0.8:1", "INVALID_ARGUMENT", method="Join", reason="x")
    assert len(rec.refused()) == REFUSAL_BURST + 1 and not not_logged(rec)
    clock.t = REFUSAL_WINDOW_S / 2
    log.sweep()  # no window has ended yet
    assert not not_logged(rec)
    clock.t = REFUSAL_WINDOW_S
    log.refused(None, "ipv4:10.0.0.7:9", "INVALID_ARGUMENT", method="PushUpdate", reason="junk")
    assert not_logged(rec) == [{"source": "ipv4:10.0.0.7", "code": "INVALID_ARGUMENT",
                                "count": 500 - REFUSAL_BURST, "window_s": REFUSAL_WINDOW_S}]
    assert len(rec.refused()) == REFUSAL_BURST + 2  # a new window logs again
    log.refused(None, "ipv4:10.0.0.7:9", "UNAUTHENTICATED", method="Heartbeat", reason="y")
    assert len(rec.refused()) == REFUSAL_BURST + 3  # another code has a window of its own


def test_every_refusal_is_accounted_for_after_flush(rec: Recorder) -> None:
    clock = Clock()
    log = RefusalLog(clock)
    n = 0
    for step in range(40):
        clock.t = step * 0.7
        for k in range(step % 7 * 9):
            log.refused(None if k % 2 else f"site{k % 5}", f"ipv4:10.0.{k % 3}.1:{k}",
                        ["INVALID_ARGUMENT", "RESOURCE_EXHAUSTED"][k % 2], method="m", reason="r")
            n += 1
        if step % 5 == 0:
            log.sweep()
    log.flush()
    counted = rec.unlogged("INVALID_ARGUMENT") + rec.unlogged("RESOURCE_EXHAUSTED")
    assert len(rec.refused()) + counted == n and counted > 0


def test_sources_are_bounded(rec: Recorder) -> None:
    clock = Clock()
    log = RefusalLog(clock)
    for k in range(REFUSAL_SOURCES + 300):
        for _ in range(2):
            log.refused(f"id{k}", "ipv4:10.0.0.1:1", "PERMISSION_DENIED", method="m", reason="r")
    assert log.held <= REFUSAL_SOURCES + 1
    log.flush()
    counted = rec.unlogged("PERMISSION_DENIED")
    assert len(rec.refused()) + counted == 2 * (REFUSAL_SOURCES + 300)
    assert any(kw["source"] == "*" for kw in not_logged(rec))


def test_penalty_box_after_enough_strikes_in_a_window(rec: Recorder) -> None:
    clock = Clock()
    box = PenaltyBox(clock)
    for k in range(JUNK_STRIKES - 1):
        clock.t = k * (JUNK_WINDOW_S / JUNK_STRIKES)
        box.strike("site1")
    assert box.boxed("site1") == 0 and box.boxed("other") == 0
    clock.t = JUNK_WINDOW_S * 0.95
    box.strike("site1")
    assert box.boxed("site1") == pytest.approx(JUNK_BOX_S)
    clock.t += JUNK_BOX_S / 2
    box.strike("site1")  # junk while boxed does not lengthen the box
    assert box.boxed("site1") == pytest.approx(JUNK_BOX_S / 2)
    clock.t += JUNK_BOX_S / 2
    assert box.boxed("site1") == 0
    assert [kw["source"] for ev, kw in rec.events if ev == "penalty box"] == ["site1"]


def test_strikes_spread_over_windows_never_box(rec: Recorder) -> None:
    clock = Clock()
    box = PenaltyBox(clock)
    for k in range(10 * JUNK_STRIKES):  # just under the rate, for a long time
        clock.t = k * JUNK_WINDOW_S / (JUNK_STRIKES - 1)
        box.strike("slow")
        assert box.boxed("slow") == 0


def test_penalty_box_sources_are_bounded(rec: Recorder) -> None:
    clock = Clock()
    box = PenaltyBox(clock)
    for k in range(REFUSAL_SOURCES + 100):
        box.strike(f"id{k}")
    assert box.held == REFUSAL_SOURCES
    clock.t = JUNK_WINDOW_S  # the old windows have ended: new sources are tracked again
    box.strike("late")
    assert box.held == 1 and box.boxed("late") == 0
