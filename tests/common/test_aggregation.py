"""Aggregation is a pure weighted mean over named groups (eq. 13 and 15)."""

from __future__ import annotations

import pytest
import torch

from fmlirl.common.aggregation import (
    AggregateMode,
    RunningMean,
    aggregate,
    client_weights,
    groups_for_mode,
    weighted_mean,
)


def test_uniform_mean_is_the_papers_1_over_n() -> None:
    g = [{"w": torch.tensor([1.0, 2.0])}, {"w": torch.tensor([3.0, 6.0])}]
    out = weighted_mean(g, client_weights("uniform", [1, 5]))
    torch.testing.assert_close(out["w"], torch.tensor([2.0, 4.0]))


def test_demo_weighting() -> None:
    w = client_weights("demos", [1, 3])
    assert w == [0.25, 0.75]
    out = weighted_mean([{"w": torch.zeros(2)}, {"w": torch.ones(2)}], w)
    torch.testing.assert_close(out["w"], torch.full((2,), 0.75))


def test_dtype_kept_and_integer_buffers_pass_through() -> None:
    g = [{"w": torch.ones(3, dtype=torch.float32), "n": torch.tensor(7)},
         {"w": torch.zeros(3, dtype=torch.float32), "n": torch.tensor(7)}]
    out = weighted_mean(g, [0.5, 0.5])
    assert out["w"].dtype == torch.float32 and out["n"].dtype == torch.int64
    assert int(out["n"]) == 7
    with pytest.raises(ValueError, match="differs"):
        weighted_mean([g[0], {**g[1], "n": torch.tensor(8)}], [0.5, 0.5])


def test_mismatches_name_the_client_and_tensor() -> None:
    a = {"w": torch.ones(2)}
    with pytest.raises(ValueError, match=r"client 1.*'w'"):
        weighted_mean([a, {"w": torch.ones(3)}], [0.5, 0.5])
    with pytest.raises(ValueError, match="client 1"):
        weighted_mean([a, {"v": torch.ones(2)}], [0.5, 0.5])


def test_running_mean_equals_batch_mean() -> None:
    gen = torch.Generator().manual_seed(0)
    groups = [{"a": torch.randn(4, 3, generator=gen), "b": torch.randn(2, generator=gen)}
              for _ in range(5)]
    w = client_weights("demos", [1, 2, 3, 4, 5])
    acc = RunningMean()
    for g, wi in zip(groups, w, strict=True):
        acc.add(g, wi)
    direct = {k: sum(wi * g[k].double() for g, wi in zip(groups, w, strict=True)) for k in "ab"}
    for k in "ab":
        torch.testing.assert_close(acc.result()[k].double(), direct[k], rtol=1e-6, atol=1e-7)


def test_modes_select_groups() -> None:
    have = ("reward", "critic", "actor")
    assert groups_for_mode("dual", have) == have
    assert groups_for_mode(AggregateMode.Q_ONLY, have) == ("critic", "actor")
    assert groups_for_mode("reward_only", have) == ("reward",)
    assert groups_for_mode("none", have) == ()
    assert groups_for_mode("dual", ("reward", "critic")) == ("reward", "critic")
    merged = aggregate([{"reward": {"t": torch.ones(1)}}, {"reward": {"t": torch.zeros(1)}}],
                       [0.5, 0.5], ["reward"])
    assert float(merged["reward"]["t"]) == 0.5


@pytest.mark.parametrize("weighting", ["uniform", "demos"])
def test_mean_does_not_depend_on_arrival_order(weighting: str) -> None:
    """The server folds updates in as they arrive: any order must give the same float32 bits."""
    import itertools

    from fmlirl.common.aggregation import aggregation_weights

    gen = torch.Generator().manual_seed(0)
    groups = [{"w": torch.randn(200_000, generator=gen) * 10 ** (i - 1)} for i in range(3)]
    w = aggregation_weights(weighting, [3, 1, 7])
    ref = weighted_mean(groups, w)["w"]
    for perm in itertools.permutations(range(3)):
        out = weighted_mean([groups[i] for i in perm], [w[i] for i in perm])["w"]
        assert torch.equal(out, ref), perm
    expected = sum(wi * g["w"].double() for wi, g in zip(w, groups, strict=True)) / sum(w)
    torch.testing.assert_close(ref.double(), expected, rtol=1e-7, atol=1e-7)


def test_refused_update_leaves_the_running_sums_untouched() -> None:
    from fmlirl.common.aggregation import RunningMean

    acc = RunningMean()
    acc.add({"a": torch.ones(2), "b": torch.zeros(3)}, 1.0)
    before = acc.result()
    with pytest.raises(ValueError, match="tensor 'b'"):  # 'a' fits, 'b' does not
        acc.add({"a": torch.full((2,), 5.0), "b": torch.zeros(4)}, 1.0)
    after = acc.result()
    assert acc.count == 1 and all(torch.equal(before[k], after[k]) for k in before)
