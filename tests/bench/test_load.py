"""``fml bench load`` end to end at a small size: a real fml-server, clients speaking the protocol
over mutual TLS, stalled and garbage-sending peers; what it reports is what the run did."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from fmlirl.bench.load import main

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
    assert "| clients |" in (tmp_path / "t.md").read_text()


def test_fold_cost(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--fold-cost"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    got = dict(kv.split("=") for kv in line.split())
    assert list(got) == ["sha256_ms", "decode_and_check_ms", "running_mean_add_ms", "total_ms"]
    parts = [float(got[k]) for k in list(got)[:3]]
    assert all(v > 0 for v in parts) and float(got["total_ms"]) == pytest.approx(sum(parts), abs=2e-3)
