"""``fml bench paper``: the quick tier end to end (resumable, atomic cells, counted env steps),
the client-data mapping, table formatting and claims on synthetic cells, and the dry runs of the
cpu and paper tiers."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fmlirl.bench.paper import cells as cells_mod
from fmlirl.bench.paper import figures
from fmlirl.bench.paper.cells import client_shards, level_paths, level_pools, read_cell, write_cell
from fmlirl.bench.paper.cli import main
from fmlirl.bench.paper.cost import dry_run
from fmlirl.bench.paper.report import claims, components_rows, late_return, table1_rows
from fmlirl.bench.paper.tiers import (
    CELL_VERSION,
    EXPERIMENTS,
    TIERS,
    Cell,
    exp_cells,
    is_finite,
    method_config,
    with_overrides,
)
from fmlirl.bench.provenance import git_state
from fmlirl.common.config import ConfigError
from fmlirl.common.shards import Shard, save_shard
from fmlirl.irl.config import LearnerConfig

QUICK = TIERS["quick"]
FINITE = ["fmlirl/Gridworld-v0", "FrozenLake8x8-v1"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The quick tier, every experiment, seed 0, into a temporary cells dir and output dir."""
    root = tmp_path_factory.mktemp("bench_paper")
    cells, out = root / "cells", root / "results" / "quick"
    assert main(["--tier", "quick", "--seeds", "0", "--cells-dir", str(cells), "--out", str(out),
                 "--no-progress"]) == 0
    return cells, out


TIMING = {"wall_seconds", "finished", "command"}
"""What a cell record may differ in between two runs of the same code: when and how it ran."""


def test_ray_executor_writes_the_local_executors_cells(quick_run: tuple[Path, Path],
                                                       tmp_path: Path) -> None:
    """The quick tier's finite tasks (every experiment, seed 0), as Ray tasks on a local Ray of
    2 CPUs: the same cell files, each record equal to the local executor's (bar its timing and
    command), the learned rewards equal tensor for tensor, bit for bit; a rerun runs nothing.
    Pendulum's cells are left out: they would only repeat the check at 30 s more of CI."""
    from fmlirl.common.tensors import load_tensors

    local, _ = quick_run
    cells = tmp_path / "cells"
    args = ["--tier", "quick", "--seeds", "0", "--tasks", *FINITE, "--cells-dir", str(cells),
            "--out", str(tmp_path / "out"), "--no-progress", "--executor", "ray", "--ray-cpus", "2"]
    assert main(args) == 0
    def records(root: Path) -> dict[str, Path]:
        return {str(p.relative_to(root)): p for p in root.rglob("*.json") if "work" not in p.parts}

    ray_cells = records(cells)
    local_cells = {n: p for n, p in records(local).items() if not n.startswith("Pendulum")}
    assert sorted(ray_cells) == sorted(local_cells) and len(ray_cells) > 30
    rewards = 0
    for name, path in ray_cells.items():
        a, b = json.loads(path.read_text()), json.loads(local_cells[name].read_text())
        assert {k: v for k, v in a.items() if k not in TIMING} == {
            k: v for k, v in b.items() if k not in TIMING}, name
        assert "--executor ray" in a["command"]
        if "reward_file" in a:
            ra, rb = load_tensors(cells / a["reward_file"]), load_tensors(local / b["reward_file"])
            assert ra.keys() == rb.keys()
            assert all(torch.equal(ra[k], rb[k]) for k in ra), name
            rewards += bool(ra)
    print(f"\n{len(ray_cells)} cells, {rewards} learned rewards")
    assert rewards > 30
    before = {n: p.stat().st_mtime_ns for n, p in ray_cells.items()}
    assert main(args) == 0  # resumable: every cell is on disk
    assert {n: p.stat().st_mtime_ns for n, p in records(cells).items()} == before


def test_quick_tier_writes_every_report(quick_run: tuple[Path, Path]) -> None:
    cells, out = quick_run
    for name in ("table1.md", "table1.png", "fig2.png", "fig3.png", "fig4.png", "transfer.md",
                 "claims.json"):
        assert (out / name).stat().st_size > 0, name
    assert (out.parent / "README.md").read_text().count("| **") >= 7  # one verdict per claim
    table = (out / "table1.md").read_text()
    for task in ("fmlirl/Gridworld-v0", "FrozenLake8x8-v1", "Pendulum-v1"):
        assert task in table
    assert "n/a (finite MDP)" in table and "not run" not in table.split("## Table II")[0]
    expected = {c.path(cells) for exp in EXPERIMENTS for c in exp_cells(QUICK, exp, seeds=[0])}
    assert {p for p in cells.rglob("*.json") if "work" not in p.parts} == expected


def test_cells_record_commit_command_seeds_and_counted_env_steps(quick_run: tuple[Path, Path]) -> None:
    cells, _ = quick_run
    t = QUICK.task("Pendulum-v1")
    cell = Cell("Pendulum-v1", 3, t.long, "fmlirl", 0, t.rounds, t.local_steps)
    rec = read_cell(cell.path(cells))
    assert rec is not None
    assert re.fullmatch(r"[0-9a-f]{40}", rec["commit"]["sha"]) and isinstance(rec["commit"]["dirty"], bool)
    assert rec["command"].startswith("fml bench paper --tier quick")
    assert rec["seeds"] == {"run": 0, "clients": [0, 1, 2], "init": 0}
    assert rec["wall_seconds"] > 0
    irl = t.learner.irl
    # Pendulum never terminates: every agent trajectory runs L steps, every evaluation 200.
    per_local_step = irl.env_steps + irl.agent_trajectories * t.long
    assert rec["env_steps"] == 3 * t.rounds * t.local_steps * per_local_step
    assert rec["eval_env_steps"] == 3 * t.rounds * irl.eval_episodes * 200
    res = rec["result"]
    assert len(res["true_return_per_client"]) == 3 and res["eval_episodes"] == irl.eval_episodes
    assert len(res["curve"]) == t.rounds and res["normalised_return"] is not None
    assert [d["level"] for d in rec["data"]] == [1, 2, 3]
    bc = read_cell(replace(cell, method="bc").path(cells))
    assert bc is not None and bc["env_steps"] == 0 and bc["eval_env_steps"] > 0
    transfer = read_cell(replace(cell, kind="transfer").path(cells))
    assert transfer is not None and transfer["env_steps"] == t.transfer_steps
    assert transfer["eval_env_steps"] == irl.eval_episodes * 200


def test_rerun_does_no_work_and_redoes_a_partial_cell(quick_run: tuple[Path, Path],
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    cells, out = quick_run
    names = ("table1.md", "transfer.md", "fig2.png", "fig4.png", "claims.json")
    before = {n: (out / n).read_bytes() for n in names}
    args = ["--tier", "quick", "--seeds", "0", "--cells-dir", str(cells), "--out", str(out), "--no-progress"]

    def refuse(*_: Any, **__: Any) -> dict[str, Any]:
        raise AssertionError("a finished cell was run again")

    with monkeypatch.context() as m:
        m.setattr(cells_mod, "run_cell", refuse)
        m.setattr(cells_mod, "run_transfer", refuse)
        assert main(args) == 0
        assert "0 cells ran" in capsys.readouterr().out
        assert {n: (out / n).read_bytes() for n in before} == before
        (out / "table1.md").unlink()
        assert main([*args, "--report-only"]) == 0  # runs nothing, rewrites the reports
    assert "0 cells ran" in capsys.readouterr().out
    assert {n: (out / n).read_bytes() for n in before} == before  # the same bytes: cells only
    # A cell cut short (a crash mid-write of a non-atomic writer) is not a finished cell: redone.
    t = QUICK.task("fmlirl/Gridworld-v0")
    path = Cell(t.env_id, 3, t.short, "fmlirl", 0, t.rounds, t.local_steps).path(cells)
    whole = json.loads(path.read_text())
    path.write_text(path.read_text()[:200])
    assert read_cell(path) is None
    assert main([*args, "--exp", "table1", "--tasks", t.env_id]) == 0
    assert "1 cells ran" in capsys.readouterr().out
    redone = read_cell(path)
    assert redone is not None and redone["result"]["true_return_mean"] == whole["result"]["true_return_mean"]


def test_a_transfer_whose_source_lost_its_reward_is_skipped_with_the_fix_named(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A results store that kept a run's JSON but not its work/ directory: the transfer of that
    run is skipped, named on stderr with the file and the source's command, the other cells
    run, and the dry run lists it as blocked rather than to do."""
    env = "Pendulum-v1"
    lost = next(c for c in exp_cells(QUICK, "transfer", [env], [0], ["fmlirl"], None, None)
                if c.kind == "transfer")
    kept = replace(lost, seed=1)
    for c in (lost, kept):
        src = c.source()
        write_cell(src.path(tmp_path), {"version": CELL_VERSION, "result": {"true_return_mean": 0.0},
                                        "name": src.name, "command": f"fml bench paper --seeds {c.seed}",
                                        "reward_file": f"{src.task}/work/{src.name}/reward.safetensors"})
    reward = tmp_path / kept.source().task / "work" / kept.source().name / "reward.safetensors"
    reward.parent.mkdir(parents=True)
    reward.write_bytes(b"")
    ran: list[str] = []

    def transfer(tier: object, cell: Cell, *_: Any) -> dict[str, Any]:
        ran.append(cell.name)
        return {"version": CELL_VERSION, "result": {}}

    monkeypatch.setattr(cells_mod, "run_transfer", transfer)
    counts = cells_mod.run_cells(QUICK, [lost, kept], tmp_path, "test", progress=False)
    assert counts == {"ran": 1, "kept": 0, "blocked": 1} and ran == [kept.name]
    err = capsys.readouterr().err
    assert f"skipped transfer {env} {lost.name}" in err and "reward.safetensors is missing" in err
    assert str(lost.source().path(tmp_path)) in err and "fml bench paper --seeds 0" in err
    assert read_cell(lost.path(tmp_path)) is None
    assert cells_mod.blocked_transfer(kept, tmp_path) is None
    assert cells_mod.blocked_transfer(lost.source(), tmp_path) is None  # a run is never blocked
    lines = [line for line in dry_run(QUICK, ["transfer"], [env], [0, 1], tmp_path, ["fmlirl"])
             if " transfer " in line or "cells to run" in line]
    assert len(lines) == 3, lines
    assert lines[0].endswith("s0  env steps          300  ~   0m00s  blocked: its source's reward "
                             "is missing"), lines
    assert lines[1].endswith("s1  env steps          300  ~   0m00s  done"), lines
    assert lines[2].startswith("   transfer: 0 cells to run"), lines


def test_client_mapping_cuts_one_trajectory_per_client() -> None:
    shards = client_shards(QUICK, "fmlirl/Gridworld-v0", 5, 20)
    pools = level_pools(QUICK, "fmlirl/Gridworld-v0")
    for i, s in enumerate(shards):
        pool, j = pools[i % 3], i // 3
        assert s.num_trajectories == 1 and s.observations.shape[1] == 20
        np.testing.assert_array_equal(s.observations[0], pool.observations[j, :20])
        assert s.meta["trajectory"] == j and s.meta["mean_return"] == pool.meta["mean_return"]
    with pytest.raises(ValueError, match="holds 3"):
        client_shards(QUICK, "fmlirl/Gridworld-v0", 10, 20)


def test_paper_layout_orders_levels_numerically(tmp_path: Path) -> None:
    root = tmp_path / "paper" / "Pendulum-v1"
    for k in (1, 2, 10):
        obs = np.zeros((1, 4, 3), np.float32)
        save_shard(root / f"level{k}_{1 - k / 20:.2f}.npz",
                   Shard(obs, np.zeros((1, 4, 1), np.float32), np.array([4]), {"env_id": "Pendulum-v1"}))
    (root / "experts.json").write_text("{}")
    tier = replace(TIERS["cpu"], data_root=str(tmp_path / "paper"))
    assert [p.name.split("_")[0] for p in level_paths(tier, "Pendulum-v1")] == ["level1", "level2", "level10"]


def _synthetic(method: str, task: str, n: int, length: int, seed: int,
               value: float) -> tuple[Cell, dict[str, Any]]:
    t = QUICK.task(task)
    cell = Cell(task, n, length, method, seed, t.rounds, t.local_steps)
    result = {"true_return_mean": value, "expert_best_return": 0.0, "random_return": -100.0,
              "eval_episodes": 1, "curve": []}
    return cell, {"result": result}


def test_table_marks_the_best_of_each_row() -> None:
    t = QUICK.task("Pendulum-v1")
    values = {"fmlirl": -10.0, "mlirl_alone": -30.0, "centralized": -12.0, "bc": -90.0, "gail": -50.0,
              "firl_fkl": -20.0}
    recs = dict(_synthetic(m, "Pendulum-v1", 3, t.short, s, v + s) for m, v in values.items() for s in (0, 1))
    recs.update([_synthetic("mlirl_alone", "Pendulum-v1", 3, t.long, 0, 5.0),
                 _synthetic("fmlirl", "Pendulum-v1", 3, t.long, 0, 1.0)])
    rows = [r for r in table1_rows(QUICK, recs) if r.startswith("| Pendulum-v1")]
    assert len(rows) == 2
    short, long = rows
    assert short.count("**") == 2 and "**-9.5 ± 0.5**" in short  # fmlirl, mean of -10 and -9
    assert "-29.5 ± 0.5" in short and "**-29.5" not in short
    assert "**5 ± 0**" in long and "| 1 ± 0 |" in long and long.count("not run") == 4


def test_late_return_and_reward_terms() -> None:
    """late_return averages the evaluations after round M/2 (a last-round collapse barely moves
    it); the reward-terms table averages each term over seeds."""
    t = QUICK.task("Pendulum-v1")
    cell, rec = _synthetic("fmlirl", "Pendulum-v1", 3, t.short, 0, -900.0)
    rec["cell"] = {"rounds": 4}
    rec["result"]["curve"] = [{"round": r, "true_return_mean": v}
                              for r, v in [(1, -1000.0), (2, -500.0), (3, -200.0), (4, -900.0)]]
    assert late_return(rec) == pytest.approx(-550.0)  # rounds 3 and 4 only
    rec["result"]["curve"] = []
    assert late_return(rec) == -900.0  # no curve: the final return
    recs = {}
    for seed, (dist, ctrl) in enumerate([(-10.0, -2.0), (-14.0, -4.0)]):
        c, r = _synthetic("firl_fkl", "Pendulum-v1", 3, t.long, seed, dist + ctrl)
        r["result"]["true_return_components"] = {"reward_dist": dist, "reward_ctrl": ctrl}
        recs[c] = r
    recs[cell] = rec  # no terms: not listed
    rows = components_rows(QUICK, recs)
    assert rows[0].startswith("| Pendulum-v1") and "`reward_ctrl` | `reward_dist`" in rows[0]
    assert rows[2] == f"| (3, {t.long}) | f-IRL (FKL) | 2 | -15 | -3 | -12 |" and len(rows) == 4


def test_claims_are_computed_from_cells(tmp_path: Path) -> None:
    """With no cells every claim is "not run yet"; written cells decide a verdict."""
    assert {c["verdict"] for c in claims(QUICK, tmp_path)} == {"not run yet"}
    t = QUICK.task("Pendulum-v1")
    for method, value in (("fmlirl", -5.0), ("mlirl_alone", -50.0)):
        for n in (3, 5):
            cell, rec = _synthetic(method, "Pendulum-v1", n, t.long, 0, value)
            write_cell(cell.path(tmp_path), {**rec, "version": CELL_VERSION})
    alone = "F-ML-IRL beats each client alone (ML-IRL on its own trajectory)"
    verdicts = {c["claim"]: c["verdict"] for c in claims(QUICK, tmp_path)}
    assert verdicts[alone] == "holds"
    for method, value in (("fmlirl", -60.0), ("mlirl_alone", -50.0)):
        cell, rec = _synthetic(method, "Pendulum-v1", 3, t.short, 0, value)
        write_cell(cell.path(tmp_path), {**rec, "version": CELL_VERSION})
    verdicts = {c["claim"]: c["verdict"] for c in claims(QUICK, tmp_path)}
    assert verdicts[alone] == "mostly holds (2 of 3)"
    assert verdicts["dual aggregation beats aggregating only Q (q_only) or only the reward"] == "not run yet"
    firl = "F-ML-IRL beats f-IRL (FKL)"
    assert verdicts[firl] == "not run yet"
    for n, value in ((3, -70.0), (5, -1.0)):  # f-IRL below F-ML-IRL at N = 3 (L long), above at 5
        cell, rec = _synthetic("firl_fkl", "Pendulum-v1", n, t.long, 0, value)
        write_cell(cell.path(tmp_path), {**rec, "version": CELL_VERSION})
    assert {c["claim"]: c["verdict"] for c in claims(QUICK, tmp_path)}[firl] == "mixed (1 of 2)"


def test_tiers_run_f_irl_with_the_reference_codes_expert_resampling() -> None:
    """Every tier's f-IRL pools 10 resampled expert trajectories into its covariance; the config
    default (0) stays Ni et al.'s estimator over agent trajectories only."""
    assert LearnerConfig().irl.firl_expert_resample == 0
    for tier in TIERS.values():
        for t in tier.tasks:
            if not is_finite(t.env_id):
                assert method_config(t, "firl_fkl").irl.firl_expert_resample == 10, t.env_id


def test_dry_runs_list_every_cell_with_its_budget(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["--tier", "paper", "--dry-run", "--cells-dir", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "== table1: 360 cells" in text  # 5 tasks x 2 N x 2 L x 6 methods x 3 seeds
    assert "== fig2: 24 cells" in text  # N = 3, 5, 10, 30 x (F-ML-IRL, alone) x 3 seeds
    # One F-ML-IRL cell: 3 clients x M 200 x T 5 x (5000 SAC steps + 10 agent trajectories of 1000).
    line = next(ln for ln in text.splitlines()
                if "Hopper-v5" in ln and "N=3 " in ln and "L=1000" in ln and " fmlirl " in ln)
    assert "M=200" in line and "T=5" in line and f"{3 * 200 * 5 * (5000 + 10 * 1000):,d}" in line
    assert re.search(r"total to run: ~\d+h\d\dm", text)
    assert main(["--tier", "cpu", "--dry-run", "--exp", "table1", "--cells-dir", str(tmp_path)]) == 0
    cpu = capsys.readouterr().out
    # 2 N x 2 L x 6 methods x seeds (Pendulum 3, Reacher 3, HalfCheetah 2).
    assert "== table1: 192 cells" in cpu and cpu.count(" todo") == 192
    assert "HalfCheetah-v5" in cpu


def test_a_run_without_its_demonstrations_is_refused_up_front(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(TIERS, "cpu", replace(TIERS["cpu"], data_root=str(tmp_path / "none")))
    assert main(["--tier", "cpu", "--dry-run", "--exp", "fig2", "--cells-dir", str(tmp_path)]) == 0
    assert "data Reacher-v5 (up to 10 clients, L up to 50): NOT READY" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="demonstrations missing"):
        main(["--tier", "cpu", "--exp", "fig2", "--cells-dir", str(tmp_path / "cells"),
              "--out", str(tmp_path / "out")])
    assert not (tmp_path / "cells").exists()


def test_a_variant_overrides_every_tasks_learner_and_keeps_its_cells_apart(
        capsys: pytest.CaptureFixture[str]) -> None:
    tier = with_overrides(TIERS["cpu"], ["irl.reward_weight_decay=0", "sac.alpha=0.1"])
    for t, base in zip(tier.tasks, TIERS["cpu"].tasks, strict=True):
        assert t.learner.irl.reward_weight_decay == 0 and t.learner.sac.alpha == 0.1
        assert t.learner.irl.env_steps == base.learner.irl.env_steps  # the rest unchanged
    assert "Variant: irl.reward_weight_decay=0, sac.alpha=0.1" in tier.note
    budget = with_overrides(TIERS["mujoco"], ["task.rounds=16", "irl.reward_lr=3e-4"])
    for t, base in zip(budget.tasks, TIERS["mujoco"].tasks, strict=True):
        assert (t.rounds, t.local_steps, t.eval_every) == (16, base.local_steps, base.eval_every)
        assert t.learner.irl.reward_lr == 3e-4
    # M is in a cell's name: the variant's cells are its own, even in the tier's directory.
    names = {c.name for c in exp_cells(budget, "table1", ["Hopper-v5"], [0], ["fmlirl"])}
    assert names == {"n3_L200_M16_T5_fmlirl_s0", "n3_L1000_M16_T5_fmlirl_s0"}
    long = exp_cells(budget, "table1", ["Hopper-v5"], [0], ["fmlirl"], lengths=[1000])
    assert [c.name for c in long] == ["n3_L1000_M16_T5_fmlirl_s0"]
    fig2 = exp_cells(budget, "fig2", None, [1], ["mlirl_alone"], clients=[3, 10])
    assert [(c.clients, c.length) for c in fig2] == [(3, 1000), (10, 1000)]
    for bad in ["irl.bogus=1", "reward_lr=1", "irl.reward_lr", "task.seeds=[1]", "task.rounds=0",
                "task.rounds=2.5", "task.local_steps=true", "task.eval_every=x"]:
        with pytest.raises(ConfigError, match="--set"):
            with_overrides(TIERS["cpu"], [bad])
    with pytest.raises(ConfigError, match="go together"):
        main(["--tier", "cpu", "--set", "irl.reward_lr=1e-4", "--dry-run"])
    with pytest.raises(ConfigError, match="--variant"):
        main(["--tier", "cpu", "--set", "irl.reward_lr=1e-4", "--variant", "../x", "--dry-run"])
    assert main(["--tier", "cpu", "--exp", "fig4", "--tasks", "Pendulum-v1", "--methods", "fmlirl",
                 "--set", "irl.reward_lr=1e-4", "--variant", "lr1e-4", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "cells dir results/cpu/variants/lr1e-4/cells" in out
    assert "fig4: 3 cells" in out and "q_only" not in out


def test_git_state_ignores_benchmark_outputs(tmp_path: Path) -> None:
    """A report rewritten under docs/results/ (by a concurrent run) does not mark a cell's commit
    dirty; a change to code does, seen from a subdirectory too."""
    import subprocess

    def git(*args: str) -> None:
        subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args],
                       cwd=tmp_path, check=True, capture_output=True)

    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "irl").mkdir()
    (tmp_path / "docs" / "results" / "table1.md").write_text("a\n")
    (tmp_path / "irl" / "x.py").write_text("a = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "init")
    sub = tmp_path / "irl"
    assert git_state(sub)["dirty"] is False
    (tmp_path / "docs" / "results" / "table1.md").write_text("b\n")
    assert git_state(sub)["dirty"] is False
    (tmp_path / "irl" / "x.py").write_text("a = 2\n")
    assert git_state(sub)["dirty"] is True


def test_git_state_names_the_checkout_the_code_came_from(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Started from a directory outside any checkout, a benchmark still records the commit of
    the code it imported (it recorded "unknown" before)."""
    import subprocess

    import fmlirl.bench.provenance as prov

    root = prov._checkout()
    if root is None:
        pytest.skip("an installed copy, not a checkout")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                          check=True).stdout.strip()
    monkeypatch.chdir(tmp_path)
    assert git_state()["sha"] == head


def test_extra_methods_run_as_a_variant_with_their_own_table_column(tmp_path: Path) -> None:
    """--extra-methods adds a Table I method the tier does not list (f-IRL RKL here), only as a
    variant; its cells run and the variant's Table I gets the column."""
    with pytest.raises(ConfigError, match="go together"):
        main(["--tier", "quick", "--extra-methods", "firl_rkl", "--dry-run"])
    cells, out = tmp_path / "cells", tmp_path / "out"
    assert main(["--tier", "quick", "--exp", "table1", "--tasks", "Pendulum-v1", "--seeds", "0",
                 "--extra-methods", "firl_rkl", "--methods", "firl_rkl", "--variant", "rkl",
                 "--cells-dir", str(cells), "--out", str(out), "--no-progress"]) == 0
    names = sorted(p.name for p in cells.rglob("*.json") if "work" not in p.parts)
    assert names and all("_firl_rkl_s0" in n for n in names) and len(names) == 4
    rec = read_cell(next(p for p in cells.rglob("*.json") if "work" not in p.parts))
    assert rec is not None and rec["method"] == {"irl_method": "rkl", "aggregate": "none"}
    table = (out / "table1.md").read_text()
    assert "f-IRL (RKL)" in table and "Table I adds firl_rkl" in table


def test_mujoco_tier_centralized_spends_the_federations_budget() -> None:
    """Table II compares like with like: with ``centralized_total`` the centralized learner runs
    N x the env steps and agent trajectories per local step (the same M T reward steps); the
    cpu tier's centralized cells spent one client's budget and still do."""
    mujoco, cpu = TIERS["mujoco"], TIERS["cpu"]
    hopper = mujoco.task("Hopper-v5")
    one = hopper.learner.irl
    for n in (3, 10):
        c = method_config(hopper, "centralized", n).irl
        assert (c.env_steps, c.agent_trajectories) == (n * one.env_steps, n * one.agent_trajectories)
        assert method_config(hopper, "fmlirl", n).irl.env_steps == one.env_steps
    reacher = cpu.task("Reacher-v5")
    assert method_config(reacher, "centralized", 3).irl.env_steps == reacher.learner.irl.env_steps
    fig2 = exp_cells(mujoco, "fig2")
    assert {c.method for c in fig2} == {"fmlirl", "centralized", "mlirl_alone", "fedavg_bc",
                                        "fedavg_gail"}
    assert {c.clients for c in fig2} == {3, 5, 10}
    assert {(c.task, c.length) for c in exp_cells(mujoco, "table1")} == {
        ("Hopper-v5", 200), ("Hopper-v5", 1000), ("Walker2d-v5", 200), ("Walker2d-v5", 1000)}
    # Reward transfer at every N of Figure 2 for F-ML-IRL and centralized (issue 34, item 5);
    # every source at Table I's N.
    transfers = {(c.clients, c.method) for c in exp_cells(mujoco, "transfer") if c.kind == "transfer"}
    assert {(n, m) for n in (5, 10) for m in ("fmlirl", "centralized")} <= transfers
    assert (3, "gail") in transfers and (5, "gail") not in transfers and (5, "true_reward") not in transfers
    assert method_config(hopper, "gail").irl.gail_reward == "-log(1-D)"
    assert method_config(reacher, "gail").irl.gail_reward == "log D"  # what its cells ran


def test_fig3_says_where_m_t_is_not_held() -> None:
    cpu = TIERS["cpu"]
    assert cpu.fig3_uneven() == [25]  # M T = 40: T = 25 runs M = 1
    assert all(TIERS[t].fig3_uneven() == [] for t in ("quick", "paper", "mujoco"))
    rows = {c.local_steps: c.rounds for c in exp_cells(cpu, "fig3") if c.local_steps != 5 or c.length == 50}
    assert rows[25] == 1 and rows[10] == 4 and rows[1] == 40


def test_fig2_draws_every_method_the_tier_runs(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Figure 2 plots the tier's fig2 methods, centralized included where the tier runs it (the
    mujoco tier's figure once drew F-ML-IRL and alone only)."""
    mujoco = TIERS["mujoco"]
    curve = [{"round": 2, "true_return_mean": 1.0}, {"round": 4, "true_return_mean": 2.0}]
    recs: dict[Cell, dict[str, Any]] = {c: {"result": {"curve": curve}}
                                        for c in exp_cells(mujoco, "fig2", None, [0])}
    drawn: list[tuple[str, ...]] = []
    monkeypatch.setattr(figures, "_curve_panels",
                        lambda recs, panels, series, path: drawn.append(tuple(m for m, _ in series)))
    assert figures.fig2(mujoco, recs, tmp_path / "fig2.png")
    assert drawn == [("fmlirl", "centralized", "mlirl_alone", "fedavg_bc", "fedavg_gail")]
