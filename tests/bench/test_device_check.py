"""``fml bench device --devices cpu cpu --tiny``: the device check's code path on a CPU-only
machine (the same device twice: bit-for-bit equal, so it must pass); its report and JSON."""

from __future__ import annotations

import json
from pathlib import Path

from fmlirl.bench.device_check import main


def test_cpu_against_cpu_is_equal_and_reported(tmp_path: Path) -> None:
    assert main(["--devices", "cpu", "cpu", "--tiny", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "device-check.json").read_text())
    eq = result["equivalence"]
    assert eq["init_equal"] and eq["update_relative_diff"] == 0.0
    assert eq["run_reward_relative_diff"] == 0.0 and eq["passed"]
    assert result["timing"]["cpu"]["seconds_per_local_step"] > 0
    text = (tmp_path / "device-check.md").read_text()
    assert "| passed | True |" in text and "| cpu |" in text
