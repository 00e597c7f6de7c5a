"""Update compression: error bounds, the wire format the server checks, hostile coded updates."""

from __future__ import annotations

import pytest
import torch

from fmlirl.common.compression import (
    SCALES,
    CodecError,
    CompressionConfig,
    decode_group,
    encode_group,
    roundtrip,
    roundtrip_groups,
    wire_spec,
)
from fmlirl.common.wire import (
    WireLimits,
    decode_groups,
    encode_groups,
    group_spec,
    serialize_groups,
)
from fmlirl.server.rounds import Code, OpenRound, RefusedError


def group(seed: int = 0, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"net.0.weight": torch.randn(16, 8, generator=g) * scale,
            "net.0.bias": torch.randn(16, generator=g) * scale,
            "theta": torch.randn(5, generator=g, dtype=torch.float64) * scale,
            "steps": torch.tensor([3, 4], dtype=torch.int64),
            "empty": torch.zeros(0, 4)}


def spec_of(g: dict[str, torch.Tensor]) -> dict[str, tuple[str, tuple[int, ...]]]:
    return group_spec({"g": g})["g"]


@pytest.mark.parametrize("with_reference", [False, True])
def test_int8_error_is_at_most_half_a_step_per_tensor(with_reference: bool) -> None:
    ref = group(1) if with_reference else None
    x = group(2)
    if ref is not None:  # a round's update: close to the model it started from
        x = {n: ref[n] + 0.01 * (t - ref[n]) if t.is_floating_point() else t
             for n, t in x.items()}
    wire = encode_group(x, "int8", ref)
    assert wire["net.0.weight"].dtype == torch.int8 and wire[SCALES].dtype == torch.float32
    assert wire[SCALES].shape == (4,)  # one per floating tensor, the empty one included
    back = decode_group(wire, "int8", spec_of(x), ref)
    assert list(back) == list(x)
    k = 0
    for n, t in x.items():
        assert back[n].dtype == t.dtype and back[n].shape == t.shape
        if not t.is_floating_point():
            assert torch.equal(back[n], t)
            continue
        d = t - (ref[n] if ref is not None else 0)
        step = float(wire[SCALES][k])
        k += 1
        if t.numel():
            assert step == pytest.approx(float(d.abs().max()) / 127, rel=1e-6)
            assert float((back[n] - t).abs().max()) <= step / 2 * (1 + 1e-5) + 1e-12
    if ref is not None:  # the delta is coded: 100x finer than coding the values
        assert float((back["net.0.weight"] - x["net.0.weight"]).abs().max()) < 1e-3


def test_float16_is_relative_error_of_the_delta() -> None:
    ref, x = group(1), group(2)
    back = roundtrip(x, "float16", ref)
    for n in ("net.0.weight", "theta"):
        d = x[n] - ref[n]
        assert float(((back[n] - x[n]).abs() - d.abs() * 2 ** -11).max()) <= 1e-7
    assert encode_group(x, "float16", ref)["theta"].dtype == torch.float16


def test_none_is_the_identity_and_zero_delta_codes_exactly() -> None:
    x = group(3)
    assert roundtrip(x, "none") == x
    same = roundtrip(x, "int8", x)
    assert all(torch.equal(same[n], x[n]) for n in x)
    assert float(encode_group(x, "int8", x)[SCALES].abs().max()) == 0.0


def test_wire_spec_matches_what_is_encoded() -> None:
    x = group(4)
    for codec in ("none", "float16", "int8"):
        assert group_spec({"g": encode_group(x, codec)})["g"] == wire_spec(spec_of(x), codec)
    assert wire_spec(spec_of(x), "int8")["steps"] == ("int64", (2,))


def test_bytes_shrink_as_promised() -> None:
    x = {"w": torch.randn(256, 256), "b": torch.randn(256)}
    raw = len(serialize_groups({"g": x}))
    f16 = len(serialize_groups({"g": encode_group(x, "float16")}))
    i8 = len(serialize_groups({"g": encode_group(x, "int8")}))
    assert 0.49 < f16 / raw < 0.51 and 0.24 < i8 / raw < 0.26


def test_encode_refuses_what_cannot_travel() -> None:
    x = group(5)
    with pytest.raises(CodecError, match="float16's range"):
        encode_group({**x, "net.0.bias": torch.full((16,), 1e6)}, "float16")
    with pytest.raises(CodecError, match="non-finite"):
        encode_group({**x, "net.0.bias": torch.full((16,), float("nan"))}, "int8")
    with pytest.raises(CodecError, match="reference"):
        encode_group(x, "int8", {n: t for n, t in x.items() if n != "theta"})


def test_hostile_scales_are_refused() -> None:
    x, ref = group(6), group(7)
    spec = spec_of(x)
    wire = encode_group(x, "int8", ref)
    for bad in (float("nan"), float("inf"), -1.0):
        scales = wire[SCALES].clone()
        scales[1] = bad
        with pytest.raises(CodecError, match="scales must be finite and >= 0"):
            decode_group({**wire, SCALES: scales}, "int8", spec, ref)
    with pytest.raises(CodecError, match="no int8 scale"):
        decode_group({**wire, SCALES: wire[SCALES][:2]}, "int8", spec, ref)
    # Finite scales whose product overflows: the decoded tensor is checked too.
    huge = torch.full_like(wire[SCALES], 3e38)
    with pytest.raises(CodecError, match="not all finite"):
        decode_group({**wire, SCALES: huge}, "int8", spec, ref)


def test_server_validates_coded_updates() -> None:
    """OpenRound.validate: the coded update is checked against the wire spec before decoding,
    then decoded against the round's model; anything else is INVALID_ARGUMENT."""
    x, ref = group(8), group(9)
    spec = {"reward": spec_of(x)}
    config = CompressionConfig(reward="int8")
    limits = WireLimits()

    def validate(payload: bytes) -> dict[str, torch.Tensor]:
        upd = OpenRound.validate(payload, {}, 1, ["reward"], 1, spec, limits, config,
                                 {"reward": ref})
        return upd.groups["reward"]

    ok = validate(serialize_groups({"reward": encode_group(x, "int8", ref)}))
    assert all(torch.equal(ok[n], v) for n, v in roundtrip(x, "int8", ref).items())
    bad = [serialize_groups({"reward": x}),  # float32 where int8 is the run's codec
           serialize_groups({"reward": encode_group(x, "float16", ref)}),
           serialize_groups({"reward": {n: t for n, t in encode_group(x, "int8", ref).items()
                                        if n != SCALES}}),
           serialize_groups({"reward": {**encode_group(x, "int8", ref),
                                        SCALES: torch.full((4,), float("nan"))}})]
    for payload in bad:
        with pytest.raises(RefusedError) as e:
            validate(payload)
        assert e.value.code is Code.INVALID_ARGUMENT


def test_roundtrip_groups_uses_each_groups_codec_and_the_round_reference() -> None:
    x = {"reward": group(10), "critic": group(11), "actor": group(12)}
    ref = {"reward": group(13), "critic": group(14), "actor": group(15)}
    config = CompressionConfig(reward="none", critic="int8", actor="float16")
    out = roundtrip_groups(x, config, ref)
    assert all(torch.equal(out["reward"][n], x["reward"][n]) for n in x["reward"])
    critic = roundtrip(x["critic"], "int8", ref["critic"])
    assert all(torch.equal(out["critic"][n], critic[n]) for n in x["critic"])
    first = roundtrip_groups(x, config, {})  # round 1: no model yet, the values are coded
    assert all(torch.equal(first["actor"][n], roundtrip(x["actor"], "float16")[n])
               for n in x["actor"])
    assert not CompressionConfig().active() and config.active()
    # A decode of the wire groups with the spec of the coded groups passes the generic checks.
    wire = {g: encode_group(ts, config.codec(g), ref[g]) for g, ts in x.items()}
    spec = {g: wire_spec(spec_of(ts), config.codec(g)) for g, ts in x.items()}
    decoded = decode_groups(encode_groups(wire), WireLimits(), spec)
    assert decoded["critic"][SCALES].shape == (4,)
