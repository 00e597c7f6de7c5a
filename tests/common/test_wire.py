"""Wire layer: tensor and group encoding, validation, chunking, and a loopback gRPC smoke test."""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import shutil
import subprocess
import sys
import threading
import tracemalloc
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import pytest
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmlirl.common.grpc_options import channel_options, max_message_bytes_for
from fmlirl.common.wire import (
    DEFAULT_CHUNK_SIZE,
    DTYPES,
    PROTOCOL_VERSION,
    Reassembler,
    WireError,
    WireLimits,
    chunk_groups,
    chunk_payload,
    decode_groups,
    decode_tensor,
    deserialize_groups,
    encode_groups,
    encode_tensor,
    field_sizes,
    group_spec,
    serialize_groups,
)
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc

LIMITS = WireLimits()
BIG = 4 * 1024 * 1024 + 1  # just over gRPC's default 4 MiB message limit


def bits(t: torch.Tensor) -> bytes:
    """The raw bytes of ``t``: equality here is bit-exactness (NaN payloads, -0.0 included)."""
    return t.detach().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


def assert_bit_identical(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.dtype == b.dtype
    assert a.shape == b.shape
    assert bits(a) == bits(b)


def roundtrip(t: torch.Tensor) -> torch.Tensor:
    msg = pb.Tensor.FromString(encode_tensor("t", t).SerializeToString())
    return decode_tensor(msg, LIMITS)


def big_groups() -> dict[str, dict[str, torch.Tensor]]:
    """One group of just over 4 MB plus a small second group."""
    g = torch.Generator().manual_seed(0)
    n = BIG // 4 + 1
    return {
        "critic": {"w": torch.randn(n, generator=g), "step": torch.tensor(7, dtype=torch.int64)},
        "reward": {"b": torch.randn(3, 2, generator=g, dtype=torch.float64)},
    }


# ---------------------------------------------------------------------------------------------
# Round trips.

@pytest.mark.parametrize("t", [
    torch.tensor([1.5, -0.0, float("inf"), float("-inf"), float("nan"), 1e-45], dtype=torch.float32),
    torch.tensor([[1.0 / 3.0, -2.5e300], [5e-324, 0.0]], dtype=torch.float64),
    torch.tensor([-(2**63), 2**63 - 1, 0, -1], dtype=torch.int64),
    torch.tensor([[True, False], [False, True]]),
    torch.tensor(3.25),
    torch.tensor(42, dtype=torch.int64),
    torch.tensor(True),
    torch.empty(0),
    torch.empty(0, 3, dtype=torch.int32),
    torch.tensor([1.0, 65504.0, -6e-8], dtype=torch.float16),
    torch.tensor([1.0, 3.0e38, -1.1e-38], dtype=torch.bfloat16),
    torch.tensor([-128, 127], dtype=torch.int8),
    torch.tensor([0, 255], dtype=torch.uint8),
    torch.tensor([-(2**15), 2**15 - 1], dtype=torch.int16),
    torch.tensor([-(2**31), 2**31 - 1], dtype=torch.int32),
], ids=lambda t: f"{str(t.dtype).removeprefix('torch.')}{list(t.shape)}")
def test_tensor_round_trip_is_bit_exact(t: torch.Tensor) -> None:
    assert_bit_identical(roundtrip(t), t)


def test_round_trip_of_views_and_grad_tensors() -> None:
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    assert_bit_identical(roundtrip(base.t()), base.t().contiguous())  # non-contiguous
    assert_bit_identical(roundtrip(base[1:, 2:]), base[1:, 2:].contiguous())  # storage offset
    w = torch.ones(2, 2, requires_grad=True)
    out = roundtrip(w)
    assert not out.requires_grad
    assert_bit_identical(out, w.detach())


def test_wire_format_is_little_endian_raw_bytes() -> None:
    msg = encode_tensor("x", torch.tensor([1, 256], dtype=torch.int32))
    assert (msg.dtype, list(msg.shape)) == ("int32", [2])
    assert msg.data == b"\x01\x00\x00\x00\x00\x01\x00\x00"
    assert list(encode_tensor("s", torch.tensor(1.0)).shape) == []


def test_decoded_tensor_owns_writable_memory() -> None:
    out = roundtrip(torch.zeros(4))
    out += 1  # would fail or warn on a read-only buffer
    assert out.tolist() == [1.0] * 4


def test_mlp_state_dict_round_trip() -> None:
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.ReLU(), torch.nn.BatchNorm1d(16),
                              torch.nn.Linear(16, 2))
    mlp.train()
    mlp(torch.randn(8, 5))  # moves the BatchNorm running stats and its int64 0-dim counter
    sd = mlp.state_dict()
    assert sd["2.num_batches_tracked"].dim() == 0
    groups = {"actor": dict(sd)}
    payload = serialize_groups(groups)
    back = deserialize_groups(payload, LIMITS, expected=group_spec(groups))
    assert list(back["actor"]) == list(sd)
    for name, t in sd.items():
        assert_bit_identical(back["actor"][name], t)
    clone = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.ReLU(), torch.nn.BatchNorm1d(16),
                                torch.nn.Linear(16, 2))
    clone.load_state_dict(back["actor"])
    mlp.eval()
    clone.eval()
    x = torch.randn(3, 5)
    assert torch.equal(mlp(x), clone(x))


def test_serialization_is_deterministic() -> None:
    groups = {"reward": {"a": torch.arange(4.0), "b": torch.tensor(1)}}
    assert serialize_groups(groups) == serialize_groups(groups)


def test_big_group_chunked_and_reassembled_identically() -> None:
    groups = big_groups()
    payload = serialize_groups(groups)
    assert len(payload) > BIG
    chunks = chunk_groups(groups)
    assert len(chunks) == -(-len(payload) // DEFAULT_CHUNK_SIZE) > 1
    assert all(len(c.data) <= DEFAULT_CHUNK_SIZE for c in chunks)
    r = Reassembler(LIMITS)
    done = [r.add(pb.PayloadChunk.FromString(c.SerializeToString())) for c in chunks]
    assert done == [False] * (len(chunks) - 1) + [True]
    assert r.result() == payload
    back = deserialize_groups(r.result(), LIMITS, expected=group_spec(groups))
    for g, tensors in groups.items():
        for name, t in tensors.items():
            assert_bit_identical(back[g][name], t)


def test_empty_payload_is_one_chunk() -> None:
    (chunk,) = chunk_payload(b"", 16)
    r = Reassembler(LIMITS)
    assert r.add(chunk)
    assert r.result() == b""


def test_retried_chunk_is_ignored() -> None:
    payload = bytes(range(200)) * 3
    chunks = chunk_payload(payload, 100)
    r = Reassembler(LIMITS)
    r.add(chunks[0])
    r.add(chunks[1])
    assert not r.add(chunks[1])  # the reply was lost and the client sent it again
    assert not r.add(chunks[0])
    assert r.next_index == 2
    for c in chunks[2:]:
        r.add(c)
    assert r.add(chunks[-1])  # retry after completion
    assert r.result() == payload


def test_protocol_version_and_options() -> None:
    assert PROTOCOL_VERSION == 1
    opts = dict(channel_options(8 << 20))
    assert opts["grpc.max_send_message_length"] == opts["grpc.max_receive_message_length"] == 8 << 20
    assert opts["grpc.keepalive_time_ms"] > opts["grpc.keepalive_timeout_ms"] > 0
    assert opts["grpc.http2.min_recv_ping_interval_without_data_ms"] <= opts["grpc.keepalive_time_ms"]
    assert max_message_bytes_for(DEFAULT_CHUNK_SIZE) > DEFAULT_CHUNK_SIZE
    with pytest.raises(ValueError):
        channel_options(0)


# ---------------------------------------------------------------------------------------------
# Malformed input.

def tensor_msg(**fields: Any) -> pb.Tensor:
    base: dict[str, Any] = {"name": "w", "dtype": "float32", "shape": [2], "data": b"\0" * 8}
    base.update(fields)
    return pb.Tensor(**base)


@pytest.mark.parametrize(("fields", "match"), [
    ({"dtype": "complex64"}, r"tensor 'w': dtype 'complex64' is not allowed"),
    ({"dtype": "object"}, r"dtype 'object' is not allowed"),
    ({"dtype": ""}, r"dtype '' is not allowed"),
    ({"shape": [2, -1], "data": b""}, r"tensor 'w': dimension 1 is negative"),
    ({"data": b"\0" * 7}, r"tensor 'w': data has 7 bytes but shape \[2\] of float32 needs 8"),
    ({"shape": [], "data": b""}, r"data has 0 bytes .* needs 4"),
    ({"shape": [1 << 40], "data": b""}, r"tensor 'w': shape .* exceeds the limit"),
    ({"shape": [0, 1 << 62, 1 << 62], "data": b""}, r"exceeds the limit"),
    ({"shape": [1] * 33, "data": b"\0" * 4}, r"33 dimensions"),
    ({"name": ""}, r"empty name"),
    ({"name": "x" * 1000}, r"name is 1000 characters"),
])
def test_malformed_tensor_rejected(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(WireError, match=match):
        decode_tensor(tensor_msg(**fields), LIMITS)


def test_element_limit_is_configurable() -> None:
    small = WireLimits(max_tensor_elements=10)
    ok = encode_tensor("w", torch.zeros(10))
    assert decode_tensor(ok, small).numel() == 10
    with pytest.raises(WireError, match=r"tensor 'w': shape \[11\] exceeds the limit of 10"):
        decode_tensor(encode_tensor("w", torch.zeros(11)), small)
    with pytest.raises(WireError, match="more than 15 elements"):
        decode_groups(encode_groups({"g": {"a": torch.zeros(10), "b": torch.zeros(10)}}),
                      WireLimits(max_total_elements=15))
    with pytest.raises(ValueError, match="must be a positive int"):
        WireLimits(max_chunks=0)


def test_unencodable_tensors_rejected() -> None:
    with pytest.raises(WireError, match=r"tensor 'c'.*not allowed"):
        encode_tensor("c", torch.zeros(2, dtype=torch.complex64))
    with pytest.raises(WireError, match="only dense"):
        encode_tensor("s", torch.zeros(3, 3).to_sparse())
    with pytest.raises(WireError, match="only dense"):
        encode_tensor("m", torch.zeros(3, device="meta"))


GOOD = {"reward": {"w": torch.ones(2, 3), "n": torch.tensor(4)}, "critic": {"q": torch.zeros(5)}}
SPEC = group_spec(GOOD)


def decode_with(groups: dict[str, dict[str, torch.Tensor]]) -> dict[str, dict[str, torch.Tensor]]:
    return decode_groups(encode_groups(groups), LIMITS, expected=SPEC)


@pytest.mark.parametrize(("groups", "match"), [
    ({**GOOD, "actor": {"a": torch.ones(1)}}, r"unknown group 'actor' \(expected: critic, reward\)"),
    ({"reward": GOOD["reward"]}, r"missing groups: critic"),
    ({**GOOD, "critic": {}}, r"group 'critic' lacks tensors: q"),
    ({**GOOD, "critic": {"q": torch.zeros(5), "extra": torch.zeros(1)}},
     r"group 'critic', tensor 'extra' is not expected"),
    ({**GOOD, "critic": {"q": torch.zeros(6)}}, r"group 'critic', tensor 'q': shape \[6\], expected \[5\]"),
    ({**GOOD, "critic": {"q": torch.zeros(5, dtype=torch.float64)}},
     r"tensor 'q': dtype float64, expected float32"),
    ({**GOOD, "critic": {"q": torch.tensor([0.0, float("nan"), 0, 0, 0])}},
     r"group 'critic', tensor 'q': 1 NaN and 0 Inf values"),
    ({**GOOD, "critic": {"q": torch.tensor([0.0, float("inf"), float("-inf"), 0, 0])}},
     r"tensor 'q': 0 NaN and 2 Inf values"),
])
def test_bad_groups_rejected(groups: dict[str, dict[str, torch.Tensor]], match: str) -> None:
    with pytest.raises(WireError, match=match):
        decode_with(groups)


def test_good_groups_accepted_and_nonfinite_only_when_allowed() -> None:
    back = decode_with(GOOD)
    assert back.keys() == GOOD.keys()
    inf = {"g": {"x": torch.tensor([float("inf")], dtype=torch.bfloat16)}}
    with pytest.raises(WireError, match="1 Inf"):
        decode_groups(encode_groups(inf), LIMITS)
    assert decode_groups(encode_groups(inf), LIMITS, require_finite=False)["g"]["x"].isinf().all()


def test_duplicate_names_rejected() -> None:
    t = encode_tensor("w", torch.zeros(1))
    with pytest.raises(WireError, match="group 'g' appears twice"):
        decode_groups([pb.Group(name="g"), pb.Group(name="g")], LIMITS)
    with pytest.raises(WireError, match="tensor 'w' appears twice"):
        decode_groups([pb.Group(name="g", tensors=[t, t])], LIMITS)
    with pytest.raises(WireError, match="more than 1 tensors"):
        decode_groups([pb.Group(name="g", tensors=[t, encode_tensor("v", torch.zeros(1))])],
                      WireLimits(max_tensors=1))


ALL_DTYPES = {
    f"{name}_{k}": (torch.arange(12).reshape(3, 4) - 5).to(dtype) if k == 0
    else torch.zeros(0, 3, dtype=dtype) if k == 1 else torch.tensor(7).to(dtype)
    for name, dtype in DTYPES.items() for k in range(3)}


def test_tensors_as_expected_decode_as_without_a_spec() -> None:
    """A tensor exactly as the spec expects takes the short path of decode_groups (no checks
    per field); what it decodes is bit for bit what the checked path decodes, for every dtype,
    an empty and a 0-d shape, in the spec's order whatever order was sent."""
    groups = {"a": dict(reversed(list(ALL_DTYPES.items()))), "b": {"w": torch.randn(5, 2)}}
    spec = {"b": group_spec(groups)["b"], "a": dict(group_spec(groups)["a"].items())}
    spec["a"] = dict(sorted(spec["a"].items()))
    fast = decode_groups(encode_groups(groups), LIMITS, spec)
    checked = decode_groups(encode_groups(groups), LIMITS)
    assert list(fast) == ["a", "b"] and list(fast["a"]) == list(spec["a"])
    for g, ts in checked.items():
        for n, t in ts.items():
            assert_bit_identical(fast[g][n], t)
            assert_bit_identical(fast[g][n], groups[g][n])
    msgs = encode_groups(groups)
    back = decode_groups(msgs, LIMITS, spec)["b"]["w"]
    back += 1  # its own writable memory, not the message's
    assert_bit_identical(decode_groups(msgs, LIMITS, spec)["b"]["w"], groups["b"]["w"])


def test_limits_hold_for_tensors_as_expected() -> None:
    """The short path still counts tensors and elements, and a spec that the limits do not
    allow is refused as without it."""
    groups = {"g": {"x": torch.zeros(6), "y": torch.zeros(6)}}
    spec = group_spec(groups)
    with pytest.raises(WireError, match="more than 10 elements in all groups"):
        decode_groups(encode_groups(groups), WireLimits(max_total_elements=10), spec)
    with pytest.raises(WireError, match="more than 1 tensors"):
        decode_groups(encode_groups(groups), WireLimits(max_tensors=1), spec)
    with pytest.raises(WireError, match=r"shape \[6\] exceeds the limit of 5 elements"):
        decode_groups(encode_groups(groups), WireLimits(max_tensor_elements=5), spec)
    nan = {"g": {"x": torch.zeros(6), "y": torch.tensor([0.0] * 5 + [float("nan")])}}
    with pytest.raises(WireError, match="group 'g', tensor 'y': 1 NaN and 0 Inf values"):
        decode_groups(encode_groups(nan), LIMITS, spec)
    assert decode_groups(encode_groups(nan), LIMITS, spec, require_finite=False)["g"]["y"].isnan().any()
    # A spec entry replaced after a decode (its plan cached) is what the next decode checks.
    decode_groups(encode_groups(groups), LIMITS, spec)
    spec["g"]["y"] = ("float32", (2, 3))
    with pytest.raises(WireError, match=r"tensor 'y': shape \[6\], expected \[2, 3\]"):
        decode_groups(encode_groups(groups), LIMITS, spec)


def test_field_sizes_are_the_groups_byte_sizes() -> None:
    msg = pb.GroupSet(groups=encode_groups({**GOOD, "big": {"x": torch.zeros(40_000)}}))
    payload = msg.SerializeToString()
    assert field_sizes(payload, 1) == [g.ByteSize() for g in msg.groups]
    assert field_sizes(payload, 2) == []
    # Other wire types at the top level are stepped over.
    other = pb.UpdateChunk(session_id="s", round=3, nonce="n", num_local_steps=7,
                           chunk=pb.PayloadChunk(data=payload, total=1), metrics={"m": 1.5})
    raw = other.SerializeToString()
    assert field_sizes(raw, pb.UpdateChunk.CHUNK_FIELD_NUMBER) == [other.chunk.ByteSize()]
    for cut in (1, 2, len(payload) // 2, len(payload) - 1):
        with pytest.raises(WireError, match="ends inside a field"):
            field_sizes(payload[:cut], 1)
    with pytest.raises(WireError, match="wire type 3"):
        field_sizes(b"\x0b", 1)


def test_payload_that_is_not_a_group_set_rejected() -> None:
    with pytest.raises(WireError, match="not a valid GroupSet"):
        deserialize_groups(b"\xff\xff\xff", LIMITS)
    with pytest.raises(WireError, match="exceeds the limit"):
        deserialize_groups(b"\0" * 100, WireLimits(max_payload_bytes=99))


def chunks_of(payload: bytes, size: int = 10) -> list[pb.PayloadChunk]:
    return chunk_payload(payload, size)


PAYLOAD = bytes(range(95))


def test_wrong_chunk_index_rejected() -> None:
    c = chunks_of(PAYLOAD)
    r = Reassembler(LIMITS)
    with pytest.raises(WireError, match="chunk 1 arrived first; expected chunk 0"):
        r.add(c[1])
    r.add(c[0])
    with pytest.raises(WireError, match="chunk 2 arrived out of order; expected chunk 1"):
        r.add(c[2])
    beyond = pb.PayloadChunk()
    beyond.CopyFrom(c[1])
    beyond.index = 10
    with pytest.raises(WireError, match="chunk index 10 is not below the chunk count 10"):
        r.add(beyond)
    assert r.next_index == 1  # a rejected chunk changes nothing
    for chunk in c[1:]:
        r.add(chunk)
    assert r.result() == PAYLOAD


def test_inconsistent_chunk_headers_rejected() -> None:
    c = chunks_of(PAYLOAD)
    r = Reassembler(LIMITS)
    r.add(c[0])
    for field, value in [("total", 11), ("total_size", 96), ("sha256", b"\1" * 32)]:
        bad = pb.PayloadChunk()
        bad.CopyFrom(c[1])
        setattr(bad, field, value)
        with pytest.raises(WireError, match="chunk 1 declares"):
            r.add(bad)


def test_total_size_limit_checked_before_buffering() -> None:
    r = Reassembler(WireLimits(max_payload_bytes=94))
    with pytest.raises(WireError, match="declared payload size 95 exceeds the limit of 94"):
        r.add(chunks_of(PAYLOAD)[0])
    assert r.received_bytes == 0
    lying = pb.PayloadChunk(index=0, total=2, total_size=1 << 62, sha256=b"\0" * 32, data=b"x")
    with pytest.raises(WireError, match="exceeds the limit"):
        Reassembler(LIMITS).add(lying)


@pytest.mark.parametrize(("fields", "match"), [
    ({"total": 0}, r"chunk count 0 is outside"),
    ({"total": 100}, r"100 chunks cannot hold 95 bytes"),
    ({"sha256": b"\0" * 31}, r"digest has 31 bytes"),
    ({"total": 1, "data": PAYLOAD[:10]}, r"last chunk leaves the payload at 10 bytes; declared 95"),
])
def test_bad_first_chunk_rejected(fields: dict[str, Any], match: str) -> None:
    first = chunks_of(PAYLOAD)[0]
    for field, value in fields.items():
        setattr(first, field, value)
    with pytest.raises(WireError, match=match):
        Reassembler(LIMITS).add(first)


def test_chunk_size_limits() -> None:
    with pytest.raises(WireError, match="cannot hold 95 bytes"):
        Reassembler(WireLimits(max_chunk_bytes=9)).add(chunks_of(PAYLOAD)[0])
    c = chunks_of(PAYLOAD, 30)
    r = Reassembler(WireLimits(max_chunk_bytes=29))
    with pytest.raises(WireError, match="chunk 0 has 30 bytes, limit 29"):
        r.add(c[0])
    r = Reassembler(LIMITS)
    r.add(c[0])
    overflow = pb.PayloadChunk()
    overflow.CopyFrom(c[1])
    overflow.data = b"\0" * 70
    with pytest.raises(WireError, match="overflows the declared payload size of 95"):
        r.add(overflow)
    empty = pb.PayloadChunk()
    empty.CopyFrom(c[1])
    empty.data = b""
    with pytest.raises(WireError, match="chunk 1 is empty"):
        r.add(empty)


def test_digest_mismatch_rejected_and_resets() -> None:
    c = chunks_of(PAYLOAD)
    c[4].data = b"\xee" + c[4].data[1:]
    r = Reassembler(LIMITS)
    for chunk in c[:-1]:
        r.add(chunk)
    with pytest.raises(WireError, match="digest mismatch"):
        r.add(c[-1])
    assert (r.next_index, r.received_bytes, r.complete) == (0, 0, False)
    with pytest.raises(WireError, match="incomplete"):
        r.result()


# ---------------------------------------------------------------------------------------------
# Properties: arbitrary input decodes or raises WireError, within the limits.

SMALL = WireLimits(max_tensor_elements=64, max_total_elements=128, max_ndim=4, max_tensors=8,
                   max_groups=4, max_name_length=16, max_payload_bytes=512, max_chunk_bytes=64,
                   max_chunks=16)
PROPS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

dims = st.one_of(st.integers(-3, 5), st.integers(-(2**63), 2**63 - 1))


@st.composite
def tensor_msgs(draw: st.DrawFn) -> pb.Tensor:
    """Tensor messages: half with consistent fields (some then off by a byte), half random."""
    name = draw(st.text(max_size=20))
    if draw(st.booleans()):
        dtype = draw(st.sampled_from(sorted(DTYPES)))
        shape = draw(st.lists(st.integers(0, 5), max_size=4))
        n = math.prod(shape) * torch.empty((), dtype=DTYPES[dtype]).element_size()
        data = draw(st.binary(min_size=n, max_size=n))
        if draw(st.integers(0, 5)) == 0:
            data = data[:-1] if data and draw(st.booleans()) else data + b"x"
        return pb.Tensor(name=name, dtype=dtype, shape=shape, data=data)
    return pb.Tensor(name=name, dtype=draw(st.one_of(st.sampled_from(sorted(DTYPES)), st.text(max_size=10))),
                     shape=draw(st.lists(dims, max_size=6)), data=draw(st.binary(max_size=300)))



def decode_within(limits: WireLimits, fn: Any, *args: Any) -> tuple[Any, int]:
    """``fn(*args)`` (None if it raised WireError) and the peak of memory traced meanwhile."""
    tracemalloc.start()
    try:
        try:
            out = fn(*args)
        except WireError:
            out = None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak


@PROPS
@given(tensor_msgs())
def test_decode_tensor_decodes_or_raises_wire_error(msg: pb.Tensor) -> None:
    t, peak = decode_within(SMALL, decode_tensor, msg, SMALL)
    assert peak < 64 * 1024  # the data buffer is copied through numpy, which tracemalloc sees
    if t is not None:
        assert t.numel() <= SMALL.max_tensor_elements
        assert list(t.shape) == list(msg.shape)
        assert bits(t) == msg.data or sys.byteorder == "big"


groups_msgs = st.lists(
    st.builds(lambda name, tensors: pb.Group(name=name, tensors=tensors),
              st.text(max_size=5), st.lists(tensor_msgs(), max_size=3)),
    max_size=5,
)
valid_payload = serialize_groups({"g": {"a": torch.arange(6.0).reshape(2, 3), "n": torch.tensor(2)}})


@st.composite
def payload_bytes(draw: st.DrawFn) -> bytes:
    """Random bytes, random group sets, or a valid payload with some bytes changed."""
    kind = draw(st.sampled_from(["random", "groups", "mutated"]))
    if kind == "random":
        return draw(st.binary(max_size=600))
    if kind == "groups":
        return pb.GroupSet(groups=draw(groups_msgs)).SerializeToString()
    data = bytearray(valid_payload)
    for _ in range(draw(st.integers(1, 4))):
        data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    return bytes(data)


@PROPS
@given(payload_bytes(), st.booleans())
def test_deserialize_groups_decodes_or_raises_wire_error(payload: bytes, with_spec: bool) -> None:
    spec = {"g": {"a": ("float32", (2, 3)), "n": ("int64", ())}} if with_spec else None
    out, peak = decode_within(SMALL, deserialize_groups, payload, SMALL, spec)
    assert peak < 256 * 1024
    if out is not None:
        assert len(out) <= SMALL.max_groups
        assert sum(t.numel() for g in out.values() for t in g.values()) <= SMALL.max_total_elements
        if spec is not None:
            assert {g: set(ts) for g, ts in out.items()} == {"g": {"a", "n"}}


chunk_msgs = st.builds(
    lambda index, total, size, digest, data: pb.PayloadChunk(
        index=index, total=total, total_size=size, sha256=digest, data=data),
    st.integers(0, 20), st.integers(0, 20),
    st.one_of(st.integers(0, 600), st.integers(0, 2**64 - 1)),
    st.one_of(st.binary(min_size=32, max_size=32), st.binary(max_size=40)),
    st.binary(max_size=100),
)


@PROPS
@given(st.lists(chunk_msgs, max_size=12))
def test_reassembler_takes_random_chunks_or_raises_wire_error(chunks: list[pb.PayloadChunk]) -> None:
    r = Reassembler(SMALL)
    for c in chunks:
        with contextlib.suppress(WireError):
            r.add(c)
        assert r.received_bytes <= SMALL.max_payload_bytes
    if r.complete:
        assert len(r.result()) <= SMALL.max_payload_bytes


@PROPS
@given(st.binary(max_size=600), st.integers(1, 80), st.data())
def test_reassembler_with_replayed_and_corrupted_chunks(payload: bytes, size: int,
                                                        data: st.DataObject) -> None:
    chunks = chunk_payload(payload, size)
    order = data.draw(st.lists(st.integers(0, len(chunks) - 1), max_size=2 * len(chunks) + 2))
    if data.draw(st.booleans()):
        order = list(range(len(chunks)))
    victim = data.draw(st.one_of(st.none(), st.integers(0, len(chunks) - 1)))
    if victim is not None:
        chunks[victim].data = data.draw(st.binary(max_size=90))
    r = Reassembler(SMALL)
    for i in order:
        with contextlib.suppress(WireError):
            r.add(chunks[i])
        assert r.received_bytes <= min(len(payload), SMALL.max_payload_bytes)
    if r.complete:
        assert r.result() == payload  # the digest lets nothing else through


# ---------------------------------------------------------------------------------------------
# Generated code and import hygiene.

needs_protoc = pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None,
                                  reason="grpcio-tools (the dev extra) is not installed")


def run_script(script: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=120,
                          check=False)


@needs_protoc
def test_committed_generated_code_is_up_to_date(repo: Path) -> None:
    res = run_script(repo / "scripts" / "check_proto.sh")
    assert res.returncode == 0, res.stdout + res.stderr


@needs_protoc
def test_check_proto_fails_on_stale_code(tmp_path: Path, repo: Path) -> None:
    for d in ("scripts", "proto"):
        shutil.copytree(repo / d, tmp_path / d)
    stale = tmp_path / "proto" / "v1" / "federation_pb2.py"
    stale.write_text(stale.read_text() + "# edited by hand\n")
    res = run_script(tmp_path / "scripts" / "check_proto.sh")
    assert res.returncode != 0
    assert "-# edited by hand" in res.stdout
    assert "federation_pb2.py is stale" in res.stderr


def test_wire_layer_does_not_import_grpc() -> None:
    code = ("import sys, fmlirl.common.wire, fmlirl.common.grpc_options, fmlirl.proto.v1.federation_pb2; "
            "sys.exit('grpc' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120, check=False).returncode == 0


# ---------------------------------------------------------------------------------------------
# Loopback smoke test: a real gRPC server and client on 127.0.0.1.

class PushOnlyServicer(pb_grpc.FederationServicer):
    """The chunked push path of the Federation service and nothing else (a test double)."""

    def __init__(self, limits: WireLimits) -> None:
        self.limits = limits
        self.lock = threading.Lock()
        self.uploads: dict[str, Reassembler] = {}
        self.received: dict[str, bytes] = {}

    def PushUpdate(self, request: pb.UpdateChunk, context: Any) -> pb.PushReply:  # noqa: N802
        with self.lock:
            if request.nonce in self.received:
                return pb.PushReply(accepted=True, complete=True, duplicate=True,
                                    next_chunk_index=request.chunk.total)
            r = self.uploads.setdefault(request.nonce, Reassembler(self.limits))
            try:
                done = r.add(request.chunk)
            except WireError as exc:
                return pb.PushReply(accepted=False, reason=str(exc), next_chunk_index=r.next_index)
            if done:
                self.received[request.nonce] = r.result()
                del self.uploads[request.nonce]
            return pb.PushReply(accepted=True, complete=done, next_chunk_index=r.next_index)


@pytest.fixture
def loopback() -> Iterator[tuple[PushOnlyServicer, grpc.Channel]]:
    """A server on 127.0.0.1 (port 0) with the push path and health service, and a channel to it."""
    options = channel_options(max_message_bytes_for(DEFAULT_CHUNK_SIZE))
    servicer = PushOnlyServicer(LIMITS)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2), options=options)
    channel = None
    try:
        pb_grpc.add_FederationServicer_to_server(servicer, server)
        health_servicer = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
        service = pb.DESCRIPTOR.services_by_name["Federation"].full_name
        health_servicer.set(service, health_pb2.HealthCheckResponse.SERVING)
        port = server.add_insecure_port("127.0.0.1:0")
        assert port > 0
        server.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=options)
        grpc.channel_ready_future(channel).result(timeout=10)
        yield servicer, channel
    finally:
        if channel is not None:
            channel.close()
        server.stop(grace=None).wait(timeout=10)


def test_loopback_chunked_push_and_health(loopback: tuple[PushOnlyServicer, grpc.Channel]) -> None:
    servicer, channel = loopback
    status = health_pb2_grpc.HealthStub(channel).Check(
        health_pb2.HealthCheckRequest(service="fmlirl.v1.Federation"), timeout=10)
    assert status.status == health_pb2.HealthCheckResponse.SERVING

    stub = pb_grpc.FederationStub(channel)
    groups = big_groups()
    payload = serialize_groups(groups)
    assert len(payload) > BIG

    # In one message the payload exceeds the limit we set: that is why it travels in chunks.
    (whole,) = chunk_payload(payload, len(payload))
    with pytest.raises(grpc.RpcError) as err:
        stub.PushUpdate(pb.UpdateChunk(session_id="s", round=3, nonce="n0", chunk=whole), timeout=10)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED

    chunks = chunk_payload(payload, DEFAULT_CHUNK_SIZE)
    assert len(chunks) > 4
    replies = []
    for i, chunk in enumerate(chunks):
        msg = pb.UpdateChunk(session_id="s", round=3, nonce="n1", chunk=chunk,
                             metrics={"loss": 0.5}, num_local_steps=10)
        replies.append(stub.PushUpdate(msg, timeout=10))
        if i == 1:  # a retry of a chunk whose reply was lost is harmless
            again = stub.PushUpdate(msg, timeout=10)
            assert again.accepted and again.next_chunk_index == 2
    assert all(r.accepted for r in replies), [r.reason for r in replies]
    assert [r.next_chunk_index for r in replies] == list(range(1, len(chunks) + 1))
    assert [r.complete for r in replies] == [False] * (len(chunks) - 1) + [True]
    dup = stub.PushUpdate(pb.UpdateChunk(session_id="s", round=3, nonce="n1", chunk=chunks[-1]),
                          timeout=10)
    assert dup.duplicate and dup.complete

    assert servicer.received["n1"] == payload
    back = deserialize_groups(servicer.received["n1"], LIMITS, expected=group_spec(groups))
    for g, tensors in groups.items():
        for name, t in tensors.items():
            assert_bit_identical(back[g][name], t)

    bad = pb.PayloadChunk()
    bad.CopyFrom(chunks[1])
    refused = stub.PushUpdate(pb.UpdateChunk(session_id="s", round=3, nonce="n2", chunk=bad), timeout=10)
    assert not refused.accepted
    assert "expected chunk 0" in refused.reason and refused.next_chunk_index == 0
