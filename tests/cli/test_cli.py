"""The fml command: inspect, simulate on the bundled default, settings precedence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmlirl.cli.main import SimulateSettings, main
from fmlirl.common.config import ConfigError, load_settings
from fmlirl.common.shards import bundled_shards


def test_inspect_prints_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(bundled_shards("Pendulum-v1")[0]), "--check-env"]) == 0
    out = capsys.readouterr().out
    assert "Pendulum-v1" in out and "trajectories:  5" in out


def test_inspect_broken_file_exits_nonzero_with_one_line(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, observations=np.zeros((1, 2, 3), np.float32))
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "'actions'" in err[0]


def test_simulate_default_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)  # the bundled shards are found from anywhere
    out = tmp_path / "run"
    assert main(["simulate", "--rounds", "3", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("true_return_mean", "true_return_per_client", "expert_return_per_client",
                "random_return", "rounds", "local_steps", "aggregate", "wall_seconds", "preset"):
        assert key in summary
    assert summary["rounds"] == 3 and summary["aggregate"] == "dual" and summary["preset"] == "cpu"
    assert (out / "convergence.png").stat().st_size > 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3 and "fed/grad_L_norm" in json.loads(lines[-1])


def test_settings_precedence_and_unknown_keys(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text('rounds = 7\n[sac]\nbatch_size = 32\n[finite]\nstep_size = 1.5\n')
    import argparse

    flags = argparse.Namespace(**{"sac.batch_size": "64", "rounds": None})
    s = load_settings(SimulateSettings, flags, toml, environ={"FMLIRL_FINITE__STEP_SIZE": "3.0"})
    assert s.rounds == 7 and s.sac.batch_size == 64 and s.finite.step_size == 3.0
    toml.write_text("[sac]\nbatch = 3\n")
    with pytest.raises(ConfigError, match="batch"):
        load_settings(SimulateSettings, None, toml, environ={})
    with pytest.raises(ConfigError, match="FMLIRL_NOPE"):
        load_settings(SimulateSettings, None, None, environ={"FMLIRL_NOPE": "1"})


def test_inspect_check_env_names_an_unknown_env_in_one_line(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A shard whose env id gymnasium does not know: one line naming the file and the field,
    exit 2 (as fml-client), no traceback."""
    raw = dict(np.load(bundled_shards("Pendulum-v1")[0], allow_pickle=False))
    meta = json.loads(str(raw["meta"]))
    raw["meta"] = np.array(json.dumps({**meta, "env_id": "NoSuchEnv-v9"}))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **raw)
    assert main(["inspect", str(bad), "--check-env"]) == 2
    err = capsys.readouterr().err
    assert "NoSuchEnv-v9" in err and str(bad) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
