"""``fml experts --levels``: the paper-reproduction layout, ordered levels, and the default path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fmlirl.cli.main import main
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl import experts
from fmlirl.irl.factory import space_spec
from fmlirl.irl.sac import SAC, SACConfig

ENV = "Pendulum-v1"


def test_level_fractions_spread_from_one_down() -> None:
    assert experts.level_fractions(5) == [1.0, 0.85, 0.7, 0.55, 0.4]
    assert experts.level_fractions(3, lowest=0.5) == [1.0, 0.75, 0.5]
    assert experts.level_fractions(1) == [1.0]
    with pytest.raises(ValueError):
        experts.level_fractions(0)


def test_pick_levels_distinct_and_falling() -> None:
    # random = 0, best = 100; two checkpoints near 70 (and two near 100): only one of each is used.
    scores = [(1, 10.0), (2, 41.0), (3, 70.0), (4, 70.5), (5, 100.0), (6, 99.5)]
    chosen = experts.pick_levels(scores, 0.0, [1.0, 0.7, 0.7, 0.4])
    assert [s for _, s in chosen] == [100.0, 70.0, 41.0, 10.0]
    assert len({step for step, _ in chosen}) == 4
    with pytest.raises(ValueError, match="no checkpoint left"):
        experts.pick_levels([*scores[:2], (5, 100.0)], 0.0, [1.0, 0.85, 0.7, 0.55])
    with pytest.raises(ValueError, match="beats the floor"):
        experts.pick_levels([(1, -5.0)], 0.0, [1.0])


def _fake_run(monkeypatch: pytest.MonkeyPatch, scores: list[tuple[int, float]]) -> None:
    """Replace SAC training by untrained actors with the given checkpoint scores (fast)."""

    def fake(env_id: str, steps: int, seed: int, eval_every: int, sac_config: Any,
             score_episodes: int = 20) -> experts._ScoredRun:
        spec = space_spec(env_id)
        low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
        config = sac_config or SACConfig()
        checkpoints = {step: SAC(spec.obs_dim, spec.act_dim, low, high, config, seed + i).actor_state()
                       for i, (step, _) in enumerate(scores)}
        sac = SAC(spec.obs_dim, spec.act_dim, low, high, config, seed)
        return experts._ScoredRun(sac, [], checkpoints, scores, -1000.0, 0.5, 0.25)

    monkeypatch.setattr(experts, "_train_and_score", fake)


def test_levels_layout_and_meta(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                capsys: pytest.CaptureFixture[str]) -> None:
    _fake_run(monkeypatch, [(100, -900.0), (200, -600.0), (300, -300.0), (400, -150.0)])
    out = tmp_path / "paper" / ENV
    argv = ["experts", "--env", ENV, "--levels", "3", "--trajectories", "2", "--length", "30",
            "--steps", "400", "--eval-every", "100", "--sac.hidden", "16,16", "--out", str(out)]
    assert main(argv) == 0
    assert "| level |" in capsys.readouterr().out
    names = sorted(p.name for p in out.glob("*.npz"))
    assert names == ["level1_1.00.npz", "level2_0.70.npz", "level3_0.40.npz"]
    spec = space_spec(ENV)
    metas = []
    for k, name in enumerate(names, start=1):
        shard = load_shard(out / name, spec)
        assert shard.num_trajectories == 2 and shard.observations.shape[1] == 30
        assert (shard.lengths == 30).all()  # Pendulum never terminates
        assert shard.meta["level"] == k and shard.meta["expertise"] == f"level{k}"
        metas.append(shard.meta)
    # best -150, random -1000: targets -150, -405, -660 -> checkpoints 400, 300, 200.
    assert [m["checkpoint_step"] for m in metas] == [400, 300, 200]
    evals = [m["checkpoint_eval_return"] for m in metas]
    assert evals == sorted(evals, reverse=True) and len(set(evals)) == 3
    report = json.loads((out / "experts.json").read_text())
    assert [r["file"] for r in report["levels"]] == names
    for r in report["levels"]:
        for key in ("mean_return", "std_return", "fresh_return_mean", "fresh_return_std"):
            assert np.isfinite(r[key])
    assert report["length"] == 30 and report["trajectories"] == 2 and report["sac_steps"] == 400
    assert set(report["ordered"]) == {"pool", "fresh", "above_random"}
    table = (out / "experts.md").read_text()
    assert all(f"`{n}`" in table for n in names) and "random" in table
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["level1_1.00_step400.safetensors", "level2_0.70_step300.safetensors",
                     "level3_0.40_step200.safetensors"]


def test_levels_full_episode_by_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_run(monkeypatch, [(100, -500.0), (200, -100.0)])
    out = tmp_path / "p"
    assert main(["experts", "--env", ENV, "--levels", "2", "--trajectories", "1", "--steps", "200",
                 "--sac.hidden", "16,16", "--no-checkpoints", "--out", str(out)]) == 0
    shard = load_shard(out / "level1_1.00.npz")
    assert shard.observations.shape[1] == 200  # Pendulum's time limit
    assert not (out / "checkpoints").exists()


def test_levels_untrained_run_is_a_clean_error(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """A real (tiny) SAC run that never beats random: one error line (after the progress bar),
    exit 2, no files."""
    out = tmp_path / "p"
    assert main(["experts", "--env", ENV, "--levels", "3", "--trajectories", "2", "--steps", "600",
                 "--eval-every", "300", "--sac.hidden", "16,16", "--sac.batch-size", "32",
                 "--sac.start-steps", "300", "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("fml:")]
    assert len(err) == 1 and "fml: error:" in err[0] and "train longer" in err[0]
    assert not list(tmp_path.rglob("*.npz"))


def test_levels_rejects_finite_env(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experts", "--env", "FrozenLake8x8-v1", "--levels", "3"]) == 2
    assert "continuous" in capsys.readouterr().err


def test_default_experts_path_unchanged(tmp_path: Path) -> None:
    """Without --levels: the old 0_expert / 1_medium / 2_novice layout and metadata keys."""
    out = tmp_path / "d"
    assert main(["experts", "--env", ENV, "--steps", "600", "--eval-every", "300", "--trajectories",
                 "2", "--length", "20", "--sac.hidden", "16,16", "--sac.batch-size", "32",
                 "--sac.start-steps", "300", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.glob("*.npz"))
    assert names == ["0_expert.npz", "1_medium.npz", "2_novice.npz"]
    bundled = json.loads((bundled_shards(ENV)[0].parent / "experts.json").read_text())
    made = json.loads((out / "experts.json").read_text())
    assert [set(m) for m in made] == [set(m) for m in bundled]
    assert [m["target_fraction"] for m in made[:3]] == [1.0, 0.75, 0.5]
    for name in names:
        shard = load_shard(out / name)
        assert shard.num_trajectories == 2 and shard.observations.shape[1] == 20
    assert len(list((out / "checkpoints").iterdir())) == 3
    assert not (out / "paper").exists()
