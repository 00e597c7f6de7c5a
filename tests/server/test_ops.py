"""The operators' view of a live server: /metrics scraped mid-run (round and client counts right),
/status.json, the status page in a real headless browser (Debian's chromium), and TensorBoard
event files from the server and from ``fml simulate``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from fmlirl.common.tensorboard import scalars
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server.ops import SITE_STATES, status_page

if TYPE_CHECKING:
    from tests.conftest import Cluster

ROUNDS = 2000
"""More than the test waits for (about 0.15 s a round): the run is going throughout."""


def get(port: int, path: str) -> bytes:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        assert r.status == 200
        return bytes(r.read())


def samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def rounds_done(run_dir: Path) -> int:
    p = run_dir / "state.json"
    return int(json.loads(p.read_text())["round_done"]) if p.is_file() else 0


def browser() -> str | None:
    path = shutil.which("chromium")
    if path is None and os.environ.get("FMLTEST_REQUIRE_BROWSER") == "1":
        pytest.fail("chromium is required (FMLTEST_REQUIRE_BROWSER=1) but not installed")
    return path


def chromium(exe: str, url: str, tmp: Path, *args: str) -> str:
    """One headless chromium run on ``url``; its stdout."""
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--hide-scrollbars", f"--user-data-dir={tmp / 'chromium-profile'}",
           "--window-size=900,1000", *args, url]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


@pytest.mark.multiprocess
def test_live_server_metrics_status_page_and_tensorboard(
        tmp_path: Path, cluster: Cluster, bundled: Callable[[str], list[Path]],
        wait_for: Callable[[Callable[[], Any], float, str], Any]) -> None:
    shards = bundled(GRID)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    tb = tmp_path / "tb"
    server, port = cluster.server(run_dir, [
        "--env", GRID, "--rounds", str(ROUNDS), "--local-steps", "1", "--min-clients", "3",
        "--eval-every", "5", "--final-grace-s", "20", "--metrics-port", "0",
        "--tensorboard-dir", str(tb)])
    mport = int((run_dir / "metrics_port").read_text())
    clients = [cluster.client(s, port, i) for i, s in enumerate(shards)]

    wait_for(lambda: rounds_done(run_dir) >= 6, 60, "six rounds")
    before = rounds_done(run_dir)
    m = samples(get(mport, "/metrics").decode())
    after = rounds_done(run_dir)
    assert server.poll() is None and after < ROUNDS, "the run ended before the scrape"
    assert m[("fmlirl_clients_joined", ())] == 3
    by_state = {st: m[("fmlirl_clients", (("state", st),))] for st in SITE_STATES}
    assert sum(by_state.values()) == 3
    assert by_state["silent"] == by_state["left"] == by_state["offline"] == 0
    assert before <= m[("fmlirl_rounds_completed_total", ())] <= after
    assert m[("fmlirl_rounds_planned", ())] == ROUNDS
    assert m[("fmlirl_round_open", ())] in {0, *range(before + 1, after + 2)}
    assert m[("fmlirl_run_finished", ())] == 0
    done = m[("fmlirl_rounds_completed_total", ())]
    # Every completed round counted 3 updates, and the open one up to 3 more.
    assert 3 * done <= m[("fmlirl_updates_accepted_total", ())] <= 3 * done + 3
    assert m[("fmlirl_bytes_total", (("direction", "in"), ("group", "critic"),
                                     ("kind", "wire")))] > 0
    assert ("fmlirl_true_return", ()) in m and m[("fmlirl_true_return_round", ())] % 5 == 0
    calls = {dict(k)["method"]: v for (name, k), v in m.items()
             if name == "fmlirl_requests_total" and dict(k)["code"] == "OK"}
    # One chunk an update here. A call is counted as its answer leaves, after the fold that may
    # close the round: the last round's uploads and fetches may not be counted yet.
    assert calls["Join"] >= 3 and calls["PushUpdate"] >= 3 * (done - 1)
    assert calls["WaitRound"] >= 3 * (done - 1) and calls["Heartbeat"] > 0

    status = json.loads(get(mport, "/status.json"))
    assert sorted(s["client_id"] for s in status["sites"]) == ["client0", "client1", "client2"]
    assert status["run"]["env"] == GRID and status["rounds_done"] >= before
    for s in status["sites"]:
        assert s["state"] in ("waiting", "training", "pushed")
    assert "<svg id='curve'" in get(mport, "/").decode()

    exe = browser()
    if exe is not None:
        url = f"http://127.0.0.1:{mport}/"
        dom = chromium(exe, url, tmp_path, "--dump-dom")
        assert "<table id=\"sites\">" in dom and dom.count("class=\"site ") == 3
        for name in ("client0", "client1", "client2"):
            assert f"<td>{name}</td>" in dom
        assert "Sites (3)" in dom and "id=\"curve\"" in dom and "polyline" in dom
        shot = Path(os.environ.get("FMLTEST_STATUS_SCREENSHOT", tmp_path / "status.png"))
        chromium(exe, url, tmp_path, f"--screenshot={shot}")
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000

    # TensorBoard, mid-run: a scalar per finished round row, by SB3-style sections, equal to
    # metrics.jsonl's values (the run is stopped afterwards, not waited for).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    wait_for(lambda: rounds_done(run_dir) >= 12, 60, "twelve rounds")
    rows = {r["round"]: r for r in (json.loads(ln) for ln in
                                    (run_dir / "metrics.jsonl").read_text().splitlines())}
    acc = EventAccumulator(str(tb))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"eval/true_return_mean", "irl/reward_gap_mean", "time/round_seconds",
            "comm/wire_ratio_in/critic", "clients/0/true_return"} <= tags
    timed = [e.step for e in acc.Scalars("time/round_seconds")]
    assert timed[:10] == list(range(1, 11))
    evals = [e for e in acc.Scalars("eval/true_return_mean") if e.step in rows]
    assert [e.step for e in evals][:2] == [5, 10]
    for e in evals:
        assert e.value == pytest.approx(rows[e.step]["true_return_mean"], rel=1e-6)
    assert server.poll() is None and all(c.poll() is None for c in clients)
    cluster.kill_all()


def test_simulate_writes_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from fmlirl.cli.main import main

    tb = tmp_path / "tb"
    assert main(["simulate", "--env", GRID, "--rounds", "4", "--local-steps", "1",
                 "--eval-every", "2", "--out", str(tmp_path / "run"), "--tensorboard", str(tb)]) == 0
    acc = EventAccumulator(str(tb))
    acc.Reload()
    assert [e.step for e in acc.Scalars("eval/true_return_mean")] == [2, 4]
    assert [e.step for e in acc.Scalars("time/wall_seconds")] == [1, 2, 3, 4]
    rows = [json.loads(ln) for ln in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert acc.Scalars("eval/true_return_mean")[-1].value == pytest.approx(
        rows[-1]["true_return_mean"], rel=1e-6)


def test_scalars_by_section_and_page_escapes() -> None:
    row = {"round": 3, "true_return_mean": 1.5, "irl/reward_gap_mean": 0.2, "wall_seconds": 9.0,
           "updates": 3, "wire_ratio_in": {"critic": 1.01}, "selected": [0, 1],
           "clients": [{"client": 0, "eval/true_return": 1.0}, {"client": 1}],
           "sac/x": float("nan"), "flag": True}
    assert scalars(row) == {"eval/true_return_mean": 1.5, "irl/reward_gap_mean": 0.2,
                            "time/wall_seconds": 9.0, "federation/updates": 3.0,
                            "comm/wire_ratio_in/critic": 1.01, "clients/0/true_return": 1.0}
    view = {"run": {"env": "<b>env</b>", "rounds": 10, "local_steps": 1, "aggregate": "dual",
                    "min_clients": 1, "groups": ["reward"], "compression": {}},
            "round": None, "rounds_done": 2, "finished": False, "training_done": False,
            "updates_accepted": 2,
            "sites": [{"client_id": "<script>alert(1)</script>", "index": 0, "state": "waiting",
                       "last_seen_s": 0.5, "local_step": None, "local_steps": None,
                       "selected": False, "expert_return": None}],
            "history": [{"round": 1, "true_return_mean": 0.5}, {"round": 2, "true_return_mean": 0.7}]}
    page = status_page(view)
    assert "<script>" not in page and "&lt;script&gt;" in page and "&lt;b&gt;env" in page
    assert "polyline" in page and "2 of 10 rounds" in page
