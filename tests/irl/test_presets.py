"""Named presets: the defaults a user gets fit the task, every source overrides them field by
field, ``--help`` lists them, ``summary.json`` records which one ran, and the benchmarks' cpu and
paper tiers are the presets of the same names."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from fmlirl.common.config import ConfigError, load_settings
from fmlirl.irl.config import LearnerConfig, RunSettings
from fmlirl.irl.presets import CPU, PAPER_CONTINUOUS, preset_values


def test_pendulum_gets_the_cpu_budget_and_paper_is_asked_for() -> None:
    s = RunSettings(env="Pendulum-v1")  # what `fml simulate --env Pendulum-v1` runs
    assert s.preset == "cpu"
    assert (s.rounds, s.local_steps, s.eval_every) == (16, 5, 2)
    assert (s.irl.env_steps, s.irl.agent_trajectories, s.irl.reward_lr) == (500, 5, 1e-3)
    assert (s.sac.hidden, s.sac.batch_size) == ((64, 64), 100)
    p = RunSettings(env="Pendulum-v1", preset="paper")
    assert (p.rounds, p.irl.env_steps, p.sac.hidden, p.sac.start_steps) == (200, 5000, (256, 256), 10_000)
    none = RunSettings(env="Pendulum-v1", preset="none")
    assert none.learner() == LearnerConfig() and none.rounds == 40


def test_other_tasks() -> None:
    hopper = RunSettings(env="Hopper-v5")  # not named: the generic continuous cpu budget
    assert hopper.sac.hidden == (64, 64) and hopper.irl.env_steps == 1000 and hopper.rounds == 8
    grid = RunSettings(env="fmlirl/Gridworld-v0")
    assert (grid.rounds, grid.local_steps) == (40, 5) and grid.learner() == LearnerConfig()
    assert RunSettings(env="FrozenLake8x8-v1").rounds == 25
    assert RunSettings(env="FrozenLake8x8-v1", preset="paper").rounds == 25  # as cpu
    assert preset_values("cpu", "NoSuchEnv-v0") == {}  # the env's own check reports it later
    with pytest.raises(ValueError, match="unknown preset"):
        preset_values("fast", "Pendulum-v1")


def test_every_source_overrides_the_preset_field_by_field(tmp_path: Path) -> None:
    from fmlirl.cli.main import SimulateSettings

    toml = tmp_path / "run.toml"
    toml.write_text('env = "Pendulum-v1"\n[sac]\nbatch_size = 256\n')
    flags = argparse.Namespace(**{"irl.env_steps": "50", "rounds": None})
    s = load_settings(SimulateSettings, flags, toml, environ={"FMLIRL_SAC__HIDDEN": "32,32"})
    assert s.sac.batch_size == 256 and s.irl.env_steps == 50 and s.sac.hidden == (32, 32)
    assert s.irl.reward_lr == 1e-3 and s.rounds == 16  # the rest from the preset
    p = load_settings(SimulateSettings, None, toml, environ={"FMLIRL_PRESET": "paper"})
    assert p.sac.batch_size == 256 and p.rounds == 200
    with pytest.raises(ConfigError, match="preset"):
        load_settings(SimulateSettings, None, None, environ={"FMLIRL_PRESET": "turbo"})


def test_help_lists_the_presets(capsys: pytest.CaptureFixture[str]) -> None:
    from fmlirl.cli.main import main as fml
    from fmlirl.server.main import main as server

    for run in (lambda: fml(["simulate", "--help"]), lambda: server(["--help"])):
        with pytest.raises(SystemExit):
            run()
        out = capsys.readouterr().out
        assert "--preset {cpu,paper,none}" in out
        assert "cpu, Pendulum-v1: --rounds 16 --local-steps 5" in out
        assert "paper, every continuous task: --rounds 200" in out


def test_the_benchmark_tiers_are_the_presets() -> None:
    from fmlirl.bench.paper.tiers import TIERS

    for t in TIERS["cpu"].tasks:
        v = CPU[t.env_id]
        assert (t.rounds, t.local_steps, t.eval_every) == (v["rounds"], v["local_steps"], v["eval_every"])
        # Pendulum's cells keep the constant reward step they ran; the preset decays it since.
        pinned = {"reward_lr_decay": 0.0} if t.env_id == "Pendulum-v1" else {}
        assert t.learner == LearnerConfig.model_validate({"irl": {**v["irl"], **pinned},
                                                          "sac": v["sac"]})
    assert CPU["Pendulum-v1"]["irl"]["reward_lr_decay"] == 0.5
    for t in TIERS["paper"].tasks:
        assert t.rounds == PAPER_CONTINUOUS["rounds"] and t.learner.sac.hidden == (256, 256)
    # The network and the simulation give a run the same settings from the same inputs.
    from fmlirl.server.settings import ServerSettings

    server = ServerSettings.model_validate({"env": "Reacher-v5"})
    assert server.learner() == RunSettings(env="Reacher-v5").learner()


def test_help_says_what_the_preset_sets_and_leaves_the_learner_to_help_all(
        capsys: pytest.CaptureFixture[str]) -> None:
    """``--help`` once showed defaults that the preset overrides (40 rounds, where the cpu preset
    runs 16 on Pendulum) and ran to 396 lines; the learner's flags are listed by ``--help-all``
    and still work."""
    from fmlirl.cli.main import build_parser
    from fmlirl.cli.main import main as fml
    from fmlirl.server.main import main as server

    for run in (lambda a: fml(["simulate", a]), lambda a: server([a])):
        with pytest.raises(SystemExit):
            run("--help")
        short = capsys.readouterr().out
        assert "communication rounds M (default: the preset's; 40 with" in " ".join(short.split())
        assert "--sac.hidden HIDDEN" not in short and "--help-all" in short
        assert "(default: 40)" not in short
        with pytest.raises(SystemExit):
            run("--help-all")
        full = capsys.readouterr().out
        assert "--sac.hidden HIDDEN" in full and "--irl.reward-lr-decay REWARD_LR_DECAY" in full
        assert len(short.splitlines()) < 250 < len(full.splitlines())
    args = build_parser().parse_args(["simulate", "--sac.hidden", "32,32"])
    assert getattr(args, "sac.hidden") == "32,32"
