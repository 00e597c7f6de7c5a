"""``fml bench load`` end to end at a small size: a real fml-server, clients speaking the protocol
over mutual TLS, stalled and garbage-sending peers; what it reports is what the run did."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fmlirl.bench.load import CpuTrace, main

pytestmark = pytest.mark.multiprocess


def test_bench_load_small(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["--clients", "2", "4", "--stalled", "20", "--garbage", "4", "--procs", "1",
                 "--probe-clients", "1", "--out", str(out), "--docs", str(tmp_path / "t.md"),
                 "--keep"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"rss_ratio_4_2=[0-9.]+ ingest_vs_raw=[0-9.]+ honest_p99_s=[0-9.]+", last)
    res = json.loads((out / "results.json").read_text())
    assert res["last_line"] == last and res["parameters"] == 215_369
    for pt, n in zip(res["points"], (2, 4), strict=True):
        assert pt["clients"] == n and pt["updates"] == n
        assert pt["ingest_mb"] == pytest.approx(n * 0.862, rel=0.01)  # every update counted once
        assert 0 < pt["heartbeat_p50"] <= pt["heartbeat_p99"]
        assert pt["raw_mb_s"] > 0 and pt["raw_oneway_mb_s"] > 0 and pt["peak_rss_mb"] > 100
        assert 100 < pt["raw_rss_mb"] < pt["peak_rss_mb"]  # the raw server has no torch
        assert pt["log_lines"] == len((out / "work" / f"server-{n}.log").read_text().splitlines())
        assert pt["server_sockets"] >= n  # a connection of its own for every client
        # The garbage peers were answered, each refusal with INVALID_ARGUMENT (bytes that do not
        # decode) or NOT_FOUND (bytes that happen to decode, naming no session).
        assert pt["garbage_answers"].get("INVALID_ARGUMENT", 0) > 0
        rows = [json.loads(line) for line in
                (out / "work" / f"run-{n}" / "metrics.jsonl").read_text().splitlines()]
        assert len(rows) == 1 and rows[0]["updates"] == n and rows[0]["missing"] == []
        # CPU in the round: no process group used more than the machine's cores in its window.
        assert pt["window_s"] > 0 and set(pt["cpu_s"]) == {"server", "clients", "attackers"}
        assert set(pt["raw_cpu_s"]) == {"server", "clients", "window"} and pt["raw_cpu_s"]["window"] > 0
        cores = os.cpu_count() or 1
        for cpu, window in ((pt["cpu_s"], pt["window_s"]), (pt["raw_cpu_s"], pt["raw_cpu_s"]["window"])):
            assert all(0 <= v <= cores * window + 0.05 for k, v in cpu.items() if k != "window"), cpu
    docs = (tmp_path / "t.md").read_text()
    assert "| clients |" in docs and "CPU seconds in the round" in docs


def test_cpu_trace_reads_the_cpu_spent_in_a_window() -> None:
    """A process that spins for 1.5 s (timing its own CPU) and one that sleeps: over the
    spinner's window the trace reads the spinner's own count (however many cores it got) and
    about none for the sleeper."""
    spin = ("import time\nc, t = time.process_time(), time.time()\n"
            "while time.time() - t < 1.5: pass\nprint(t, time.time(), time.process_time() - c)")
    trace = CpuTrace()
    busy = subprocess.Popen([sys.executable, "-c", spin], stdout=subprocess.PIPE, text=True)
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3)"])
    trace.add("busy", busy.pid)
    trace.add("idle", idle.pid)
    t0, t1, own = map(float, busy.communicate(timeout=30)[0].split())
    time.sleep(0.2)
    trace.stop()
    idle.kill()
    idle.wait()
    assert own > 0.3  # it did spin
    assert trace.between("busy", t0, t1) == pytest.approx(own, abs=0.15)
    assert trace.between("idle", t0, t1) < 0.1


def test_cpu_trace_puts_a_late_added_process_before_the_window() -> None:
    """A process added to the trace after it has spun, then sampled at once (as the ceiling's
    senders are before they send): none of its earlier CPU falls in the window after."""
    # It spins until it has used 0.5 s of CPU (not of wall time: on a loaded machine a wall-time
    # spin gets a fraction of a core, and the CPU it was counted for fell to 0.13 s).
    script = ("import sys, time\nwhile time.process_time() < 0.5: pass\n"
              "print('spun', flush=True)\nsys.stdin.readline()\nt = time.time()\n"
              "time.sleep(0.5)\nprint(t, time.time(), flush=True)")
    trace = CpuTrace()
    late = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert late.stdout is not None and late.stdin is not None
    assert late.stdout.readline().strip() == "spun"
    trace.add("late", late.pid)
    trace.sample()
    late.stdin.write("go\n")
    late.stdin.flush()
    t0, t1 = map(float, late.stdout.readline().split())
    late.wait(timeout=30)
    trace.stop()
    assert trace.samples[-1][1]["late"] > 0.2  # its spin was counted, before the window
    assert trace.between("late", t0, t1) < 0.1


def test_fold_cost(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--fold-cost"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    got = dict(kv.split("=") for kv in line.split())
    assert list(got) == ["sha256_ms", "decode_and_check_ms", "running_mean_add_ms", "total_ms"]
    parts = [float(got[k]) for k in list(got)[:3]]
    assert all(v > 0 for v in parts) and float(got["total_ms"]) == pytest.approx(sum(parts), abs=2e-3)


def test_call_cost(capsys: pytest.CaptureFixture[str]) -> None:
    """Four connections, fifty calls each, against the bare gRPC server and a real fml-server:
    each kind of call is made (a refused call would raise) and its server CPU read."""
    assert main(["--call-cost", "4", "50"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    got = {k: float(v) for k, v in (kv.split("=") for kv in line.split())}
    assert list(got) == ["bare_unary_us", "bare_stream_us", "heartbeat_us", "wait_round_us"]
    assert all(v > 0 for v in got.values()), got  # 200 calls: some ticks of CPU each


def test_join_cost(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--join-cost", "300"]) == 0
    got = dict(kv.split("=") for kv in capsys.readouterr().out.strip().splitlines()[-1].split())
    assert list(got) == ["joins_s", "rejoins_s", "sessions"]
    assert float(got["joins_s"]) > 0 and float(got["rejoins_s"]) > 0
    assert got["sessions"] == "300"  # one a client, however often it left and joined
