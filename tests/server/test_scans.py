"""The run thread's checks that scan every session (enough active clients to open a round, every
final evaluation in) are spaced by SCAN_GAP_S, not made at every join or heartbeat that wakes it:
with N clients calling, one scan per call would cost O(N^2)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.server import coordinator
from fmlirl.server.coordinator import Coordinator
from tests.server.conftest import Grid


def test_heartbeats_do_not_each_make_the_run_thread_scan(grid: Grid, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    c = Coordinator(grid.settings(tmp_path, min_clients=50), grid.space)  # never opens a round
    sids = [c.join(f"site{i}", PROTOCOL_VERSION, 5, grid.env, grid.sp, i).session_id
            for i in range(10)]
    scans = [0]
    active = Coordinator._active

    def counted(self: Coordinator) -> list[coordinator.Session]:
        scans[0] += 1
        return active(self)

    monkeypatch.setattr(Coordinator, "_active", counted)
    stop = threading.Event()
    runner = threading.Thread(target=c.run, args=(stop,), kwargs={"poll_s": 0.2})
    runner.start()
    calls = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:  # as fast as one thread can call, with pauses that let
        for k in range(20):             # the run thread take the lock in between
            c.heartbeat(sids[k % 10], 1, 0, {})
        calls += 20
        time.sleep(0.001)
    elapsed = time.monotonic() - t0
    stop.set()
    runner.join(5)
    assert not runner.is_alive()
    assert calls > 1000
    # At most one scan per SCAN_GAP_S (and one more at each end), whatever the calls.
    assert scans[0] <= elapsed / coordinator.SCAN_GAP_S + 3, (scans[0], calls, elapsed)
