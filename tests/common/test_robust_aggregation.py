"""Robust aggregation rules (median, trimmed mean, update clipping) against hand-computed
values, independence of the arrival order, and their config."""

from __future__ import annotations

import itertools
from typing import Any

import pytest
import torch
from pydantic import ValidationError

from fmlirl.common.aggregation import (
    GroupAggregator,
    RobustConfig,
    aggregate,
    aggregation_weights,
    clip_updates,
    trim_count,
    weighted_mean,
)


def vec(*xs: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.tensor(xs, dtype=dtype)


def combine(rule: str, groups: list[dict[str, torch.Tensor]], weights: list[float] | None = None,
            reference: dict[str, torch.Tensor] | None = None, **kw: Any) -> dict[str, torch.Tensor]:
    robust = RobustConfig(reward=rule, **kw)
    out = aggregate([{"reward": g} for g in groups], weights or [1.0] * len(groups), ["reward"],
                    robust, None if reference is None else {"reward": reference})
    return out["reward"]


# ---------------------------------------------------------------------------------------------
# The rules, by hand.

def test_median_odd_and_even() -> None:
    g = [{"w": vec(1, 50)}, {"w": vec(5, -3)}, {"w": vec(2, 7)}]
    torch.testing.assert_close(combine("median", g)["w"], vec(2, 7), rtol=0, atol=0)
    g.append({"w": vec(4, 8)})  # even count: the mean of the middle two
    torch.testing.assert_close(combine("median", g)["w"], vec(3, 7.5), rtol=0, atol=0)


def test_median_and_trimmed_mean_ignore_weights() -> None:
    g = [{"w": vec(0.0)}, {"w": vec(1.0)}, {"w": vec(10.0)}]
    assert float(combine("median", g, [1, 1, 100])["w"]) == 1.0
    assert float(combine("trimmed_mean", g, [1, 1, 100], trim_fraction=0.4)["w"]) == 1.0
    assert float(combine("mean", g, [1, 1, 98])["w"]) == pytest.approx(9.81)


def test_trimmed_mean_drops_floor_fraction_at_each_end() -> None:
    g = [{"w": vec(x, -x)} for x in (0.0, 1.0, 2.0, 3.0, 100.0)]
    # N = 5, fraction 0.2: one dropped at each end, the mean of the middle three.
    torch.testing.assert_close(combine("trimmed_mean", g)["w"], vec(2, -2), rtol=0, atol=0)
    # fraction 0.1: floor(0.5) = 0 dropped, the plain (unweighted) mean.
    torch.testing.assert_close(combine("trimmed_mean", g, trim_fraction=0.1)["w"], vec(21.2, -21.2))
    assert [trim_count(n, 0.2) for n in (1, 4, 5, 9, 10)] == [0, 0, 1, 1, 2]
    for n in range(1, 30):
        for f in (0.0, 0.1, 0.25, 0.33, 0.49):
            assert n - 2 * trim_count(n, f) >= 1


def test_clip_norm_over_all_float_tensors_of_a_group() -> None:
    ref = {"a": vec(1.0), "b": vec(0.0, 0.0)}
    ups = [{"a": vec(4.0), "b": vec(4.0, 0.0)},   # delta (3, 4, 0), norm 5
           {"a": vec(1.0), "b": vec(0.0, 1.0)}]   # delta (0, 0, 1), norm 1
    clipped, norms = clip_updates(ups, ref, clip_norm=2.5, clip_factor=0.0)
    assert norms == [5.0, 1.0]
    torch.testing.assert_close(clipped[0]["a"], vec(2.5))          # 1 + 3/2
    torch.testing.assert_close(clipped[0]["b"], vec(2.0, 0.0))     # 0 + 4/2
    torch.testing.assert_close(clipped[1]["b"], vec(0.0, 1.0))     # under the limit: unchanged


def test_adaptive_clip_and_mean_keeps_weights() -> None:
    ref = {"w": vec(0.0, 0.0)}
    ups = [{"w": vec(1.0, 0.0)}, {"w": vec(0.0, 2.0)}, {"w": vec(10.0, 0.0)}]
    # Norms 1, 2, 10: median 2, factor 1.5 -> tau 3; the third becomes (3, 0).
    out = combine("mean", ups, [1, 2, 1], reference=ref, clip_factor=1.5)
    torch.testing.assert_close(out["w"], vec((1 + 3) / 4, 4 / 4))
    # Both limits: the smaller one (clip_norm 1.5) wins.
    out = combine("mean", ups, [1, 1, 1], reference=ref, clip_factor=1.5, clip_norm=1.5)
    torch.testing.assert_close(out["w"], vec((1 + 1.5) / 3, 1.5 / 3))


def test_round_one_reference_is_the_coordinate_median() -> None:
    ups = [{"w": vec(0.0)}, {"w": vec(1.0)}, {"w": vec(10.0)}]
    # No previous global model: reference = median 1; deltas -1, 0, 9, median norm 1;
    # factor 2 -> tau 2: the last update becomes 1 + 2 = 3, the mean (0 + 1 + 3) / 3.
    out = combine("mean", ups, clip_factor=2.0)
    torch.testing.assert_close(out["w"], vec(4 / 3))
    # With a previous global model of 0 instead: norms 0, 1, 10, median 1, tau 2 -> (0 + 1 + 2) / 3.
    out = combine("mean", ups, reference={"w": vec(0.0)}, clip_factor=2.0)
    torch.testing.assert_close(out["w"], vec(1.0))


def test_integer_tensors_pass_through_and_must_agree() -> None:
    g = [{"w": vec(float(i), dtype=torch.float32), "n": torch.tensor(7),
          "mask": torch.tensor([True, False])} for i in range(3)]
    for rule in ("median", "trimmed_mean", "mean"):
        out = combine(rule, g, clip_norm=0.5)
        assert out["w"].dtype == torch.float32 and out["n"].dtype == torch.int64
        assert int(out["n"]) == 7 and out["mask"].tolist() == [True, False]
    bad = [*g[:2], {**g[2], "n": torch.tensor(8)}]
    with pytest.raises(ValueError, match=r"client 2.*'n' differs"):
        combine("median", bad)


def test_default_is_the_streaming_mean_bit_for_bit() -> None:
    gen = torch.Generator().manual_seed(1)
    groups = [{"w": torch.randn(1000, generator=gen), "v": torch.randn(3, 4, generator=gen)}
              for _ in range(4)]
    w = aggregation_weights("demos", [3, 1, 7, 2])
    out = aggregate([{"reward": g} for g in groups], w, ["reward"], RobustConfig())["reward"]
    ref = weighted_mean(groups, w)
    assert all(torch.equal(out[k], ref[k]) for k in ref)
    acc = GroupAggregator("reward", RobustConfig(critic="median"))  # another group's rule
    assert not acc.buffered


@pytest.mark.parametrize("robust", [
    RobustConfig(reward="median"), RobustConfig(reward="trimmed_mean"),
    RobustConfig(reward="median", clip_factor=1.0), RobustConfig(reward="trimmed_mean", clip_norm=3.0),
    RobustConfig(reward="mean", clip_factor=1.5)], ids=["median", "trimmed", "median+clipf",
                                                        "trimmed+clipn", "mean+clipf"])
@pytest.mark.parametrize("with_reference", [False, True])
def test_robust_rules_do_not_depend_on_arrival_order(robust: RobustConfig,
                                                     with_reference: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    groups = [{"a": torch.randn(300, generator=gen) * 10 ** (i - 2),
               "b": torch.randn(7, 3, generator=gen, dtype=torch.float64) * (i + 1),
               "n": torch.tensor([1, 2])} for i in range(5)]
    reference = ({"a": torch.zeros(300), "b": torch.ones(7, 3, dtype=torch.float64),
                  "n": torch.tensor([1, 2])} if with_reference else None)
    w = aggregation_weights("demos", [3, 1, 7, 2, 5])

    def run(order: tuple[int, ...]) -> dict[str, torch.Tensor]:
        acc = GroupAggregator("reward", robust, reference)
        for i in order:
            acc.add(groups[i], w[i])
        return acc.result()

    first = run(tuple(range(5)))
    for perm in itertools.permutations(range(5)):
        out = run(perm)
        assert all(torch.equal(out[k], first[k]) for k in first), perm


# ---------------------------------------------------------------------------------------------
# Config.

def test_config_validation() -> None:
    with pytest.raises(ValidationError, match="'mean', 'median' or 'trimmed_mean'"):
        RobustConfig(reward="mode")
    for bad in ({"trim_fraction": 0.5}, {"trim_fraction": -0.1}, {"clip_norm": -1.0},
                {"clip_factor": -2.0}, {"critics": "median"}):
        with pytest.raises(ValidationError):
            RobustConfig.model_validate(bad)
    assert RobustConfig(critic="median").rule("critic") == "median"
    assert RobustConfig(critic="median").rule("reward") == "mean"
