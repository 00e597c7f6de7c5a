"""Property-based fuzzing of every decoder we own: shard loader, config loading, the coordinator's
update path (chunk reassembly, tensor codec, validation), and the allocation bounds.

Every property is deterministic (``derandomize=True``, no example database) and bounded so the
file runs in well under 30 s. For a long fuzzing run raise the number of examples per property::

    FMLIRL_FUZZ_EXAMPLES=20000 .venv/bin/pytest -q tests/server/test_fuzz.py

(``FMLIRL_FUZZ_SEED`` also changes which examples are drawn: with it set, derandomization is
off and hypothesis draws from that seed.)

``tests/common/test_wire.py`` already fuzzes ``decode_tensor``, ``deserialize_groups`` and the
``Reassembler`` on random input with small limits; this file adds what sits around them: the
coordinator must refuse (never crash on) every malformed upload and leave the global model and the
round's running sums bit-for-bit unchanged, and declared sizes far over the default limits must
be refused before anything of that size is allocated.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import time
import tracemalloc
import warnings
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument

from fmlirl.cli.main import SimulateSettings
from fmlirl.common.aggregation import RunningMean
from fmlirl.common.config import ConfigError, leaf_fields, load_settings
from fmlirl.common.shards import Shard, ShardError, SpaceSpec, bundled_shards, load_shard
from fmlirl.common.wire import (
    PROTOCOL_VERSION,
    Reassembler,
    WireError,
    WireLimits,
    chunk_payload,
    decode_groups,
    decode_tensor,
    deserialize_groups,
    encode_groups,
    serialize_groups,
)
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.coordinator import Coordinator, RefusedError
from fmlirl.server.settings import ServerSettings

GRID_SHARD = bundled_shards(GRID)[0]
GRID_SPEC = space_spec(GRID)
PENDULUM_SPEC = SpaceSpec("Pendulum-v1", "continuous", 3, 1, (-2.0,), (2.0,))

_seed = os.environ.get("FMLIRL_FUZZ_SEED")
FUZZ = settings(max_examples=int(os.environ.get("FMLIRL_FUZZ_EXAMPLES", "150")),
                derandomize=_seed is None, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def fuzz(fn: Callable[..., None]) -> Callable[..., None]:
    """The project's fuzz settings (and ``FMLIRL_FUZZ_SEED``, if set) on a property."""
    fn = FUZZ(fn)
    return seed(int(_seed))(fn) if _seed is not None else fn


def event(what: str) -> None:
    """Count an outcome in ``--hypothesis-show-statistics`` (outside a property: nothing)."""
    with contextlib.suppress(InvalidArgument):
        hypothesis.event(what)


@contextlib.contextmanager
def scratch() -> Iterator[Path]:
    """A fresh directory per example (hypothesis runs many examples in one test call)."""
    with tempfile.TemporaryDirectory(prefix="fmlirl-fuzz-") as d:
        yield Path(d)


@contextlib.contextmanager
def bounded(seconds: float) -> Iterator[None]:
    """Fail if the body took longer than ``seconds`` (a decoder must never hang)."""
    start = time.monotonic()
    yield
    took = time.monotonic() - start
    assert took < seconds, f"took {took:.1f} s"


def traced_peak(fn: Callable[[], Any]) -> tuple[BaseException | None, int]:
    """The exception ``fn()`` raised (None if none) and the peak of traced memory meanwhile."""
    tracemalloc.start()
    try:
        try:
            fn()
            err: BaseException | None = None
        except Exception as e:
            err = e
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return err, peak


# ---------------------------------------------------------------------------------------------
# Shard loader.

def _grid_arrays() -> dict[str, np.ndarray]:
    with np.load(GRID_SHARD) as z:
        return {k: z[k] for k in z.files}


def _pendulum_arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"observations": rng.normal(size=(2, 4, 3)).astype(np.float32),
            "actions": rng.uniform(-2, 2, size=(2, 4, 1)).astype(np.float32),
            "lengths": np.array([4, 3], dtype=np.int64),
            "terminals": np.zeros((2, 4), bool),
            "rewards": rng.normal(size=(2, 4)).astype(np.float32),
            "meta": np.array(json.dumps({"env_id": "Pendulum-v1"}))}


BASES = {"grid": (_grid_arrays(), GRID_SPEC), "pendulum": (_pendulum_arrays(), PENDULUM_SPEC)}
FIELDS = ["observations", "actions", "lengths", "meta", "terminals", "rewards"]
DTYPES = ["int8", "int64", "uint64", "float16", "float32", "float64", "bool", "complex64", "U3",
          "S3", "object"]
json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda kids: st.lists(kids, max_size=3)
                           | st.dictionaries(st.text(max_size=6), kids, max_size=3), max_leaves=8)


def _reshape(arr: np.ndarray, how: str) -> np.ndarray:
    if how == "lead":
        return arr[None]
    if how == "flat":
        return arr.reshape(-1)
    if how == "drop-last" and arr.ndim >= 1:
        return arr[..., 0]
    if how == "transpose":
        return arr.T
    if how == "slice0" and arr.ndim >= 1:
        return arr[:1]
    if how == "slice1" and arr.ndim >= 2:
        return arr[:, :1]
    if how == "empty" and arr.ndim >= 1:
        return arr[:0]
    if how == "widen" and arr.ndim >= 1:
        return np.concatenate([arr, arr], axis=-1)
    return arr


@st.composite
def mutated_arrays(draw: st.DrawFn) -> tuple[dict[str, np.ndarray], SpaceSpec, dict[str, tuple[int, ...]]]:
    """A valid shard's arrays with 0-3 mutations; and huge shapes to declare in some headers."""
    base, spec = BASES[draw(st.sampled_from(sorted(BASES)))]
    arrays = {k: v.copy() for k, v in base.items()}
    huge: dict[str, tuple[int, ...]] = {}
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["drop", "add", "dtype", "reshape", "nonfinite", "lengths", "meta",
                                   "index", "huge"]))
        name = draw(st.sampled_from(FIELDS))
        if op == "drop":
            arrays.pop(name, None)
        elif op == "add":
            arrays[draw(st.sampled_from(["extra", "observations.npy", "x" * 30]))] = np.zeros(3)
        elif name not in arrays:
            continue
        elif op == "dtype":
            with contextlib.suppress(ValueError, TypeError, OverflowError), np.errstate(all="ignore"):
                arrays[name] = arrays[name].astype(draw(st.sampled_from(DTYPES)))
        elif op == "reshape":
            arrays[name] = _reshape(arrays[name], draw(st.sampled_from(
                ["lead", "flat", "drop-last", "transpose", "slice0", "slice1", "empty", "widen"])))
        elif op == "nonfinite" and arrays[name].size and arrays[name].dtype.kind in "fiu":
            a = arrays[name].astype(np.float32)
            a.reshape(-1)[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from(
                [np.nan, np.inf, -np.inf]))
            arrays[name] = a
        elif op == "lengths":
            k = draw(st.integers(0, 4))
            arrays["lengths"] = np.array(draw(st.lists(
                st.one_of(st.integers(-3, 10), st.integers(-(2**63), 2**63 - 1)), min_size=k, max_size=k)),
                dtype=np.int64)
        elif op == "meta":
            arrays["meta"] = np.array(draw(st.one_of(
                st.text(max_size=30), json_values.map(json.dumps),
                st.builds(lambda e: json.dumps({"env_id": e}),
                          st.one_of(st.text(max_size=12), json_values)))))
        elif op == "index" and arrays[name].size and arrays[name].dtype.kind in "iu":
            arrays[name].reshape(-1)[draw(st.integers(0, arrays[name].size - 1))] = draw(
                st.integers(-(2**31), 2**31))
        elif op == "huge" and name in arrays:
            huge[name] = tuple(draw(st.lists(st.one_of(st.integers(0, 10), st.integers(2**20, 2**40)),
                                             max_size=4)))
    return arrays, spec, huge


def npy_bytes(arr: np.ndarray, shape: tuple[int, ...] | None = None) -> bytes:
    """``arr`` as a .npy file; with ``shape``, the header declares that shape instead (the data stays)."""
    buf = io.BytesIO()
    if shape is None:
        np.save(buf, arr, allow_pickle=True)
        return buf.getvalue()
    header = {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + arr.tobytes()


def write_npz(path: Path, arrays: dict[str, np.ndarray], compress: bool,
              huge: dict[str, tuple[int, ...]] | None = None) -> None:
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", method) as z, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # duplicate member names are a mutation
        for name, arr in arrays.items():
            z.writestr(name if name.endswith(".npy") else f"{name}.npy",
                       npy_bytes(arr, (huge or {}).get(name)))


def byte_mutations(data: bytes, draw: Callable[[st.SearchStrategy[Any]], Any]) -> bytes:
    """Zip-level damage: truncation, flipped bytes, appended garbage."""
    out = bytearray(data)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "append"]))
        if op == "truncate" and out:
            del out[draw(st.integers(0, len(out) - 1)):]
        elif op == "flip" and out:
            out[draw(st.integers(0, len(out) - 1))] ^= draw(st.integers(1, 255))
        elif op == "append":
            out += draw(st.binary(max_size=40))
    return bytes(out)


def check_shard(shard: Shard, spec: SpaceSpec | None) -> None:
    """What a returned shard guarantees."""
    obs, act, lengths = shard.observations, shard.actions, shard.lengths
    K, L = obs.shape[:2]
    assert K >= 1 and L >= 1 and lengths.dtype == np.int64 and lengths.shape == (K,)
    assert ((lengths >= 1) & (lengths <= L)).all()
    if obs.ndim == 2:
        assert obs.dtype == act.dtype == np.int64 and act.shape == obs.shape
    else:
        assert obs.ndim == act.ndim == 3 and obs.dtype == act.dtype == np.float32
        assert obs.shape[2] >= 1 and act.shape[2] >= 1
        assert np.isfinite(obs).all() and np.isfinite(act).all()
    assert isinstance(shard.meta, dict) and isinstance(shard.meta["env_id"], str)
    if spec is not None:
        assert shard.meta["env_id"] == spec.env_id
        if spec.kind == "finite":
            real = obs[shard.mask()]
            assert real.min() >= 0 and real.max() < spec.obs_dim


def load_or_shard_error(path: Path, spec: SpaceSpec | None) -> Shard | None:
    """load_shard: a valid Shard, or ShardError naming the file; anything else fails the test."""
    with bounded(10):
        try:
            shard = load_shard(path, spec)
        except ShardError as e:
            assert str(path) in str(e) and e.path == str(path)
            event(f"refused: field {e.field}")
            return None
    check_shard(shard, spec)
    event("loaded")
    return shard


@fuzz
@given(mutated_arrays(), st.booleans(), st.booleans(), st.data())
def test_mutated_shards_load_or_raise_shard_error(
        case: tuple[dict[str, np.ndarray], SpaceSpec, dict[str, tuple[int, ...]]], compress: bool,
        with_spec: bool, data: st.DataObject) -> None:
    arrays, spec, huge = case
    with scratch() as d:
        path = d / "shard.npz"
        write_npz(path, arrays, compress, huge)
        path.write_bytes(byte_mutations(path.read_bytes(), data.draw))
        load_or_shard_error(path, spec if with_spec else None)


VALID_NPZ = GRID_SHARD.read_bytes()


@fuzz
@given(st.one_of(st.binary(max_size=3000),
                 st.binary(max_size=200).map(lambda b: b"PK\x03\x04" + b),
                 st.integers(0, len(VALID_NPZ)).map(lambda n: VALID_NPZ[:n]),
                 st.binary(max_size=64).map(lambda b: VALID_NPZ[:-len(b) or None] + b)))
def test_arbitrary_bytes_load_or_raise_shard_error(blob: bytes) -> None:
    with scratch() as d:
        path = d / "any.npz"
        path.write_bytes(blob)
        load_or_shard_error(path, None)


def test_unmutated_bases_load() -> None:
    """The fuzzers start from shards that do load (else they would only test the refusals)."""
    for arrays, spec in BASES.values():
        with scratch() as d:
            write_npz(d / "ok.npz", arrays, compress=True)
            assert load_or_shard_error(d / "ok.npz", spec) is not None


def test_shard_decoder_regressions(tmp_path: Path) -> None:
    """Inputs that crashed load_shard with other exceptions (or allocated without bound)."""
    base = _grid_arrays()
    cases: dict[str, tuple[Callable[[Path], None], str]] = {}

    def plain_npy(p: Path) -> None:
        buf = io.BytesIO()
        np.save(buf, np.zeros(3))
        p.write_bytes(buf.getvalue())
    cases["plain-npy"] = (plain_npy, "not a readable .npz")  # was TypeError (no context manager)

    def raw_member(p: Path) -> None:
        write_npz(p, {k: v for k, v in base.items() if k != "meta"}, compress=False)
        with zipfile.ZipFile(p, "a") as z:
            z.writestr("meta.npy", b"not an array")
    cases["raw-member"] = (raw_member, "is not a .npy array")  # was AttributeError on bytes

    def deep_json(p: Path) -> None:
        write_npz(p, {**base, "meta": np.array("[" * 100_000 + "]" * 100_000)}, compress=True)
    cases["deep-json"] = (deep_json, "not valid JSON")  # was RecursionError

    def long_int_json(p: Path) -> None:
        write_npz(p, {**base, "meta": np.array('{"env_id": "x", "n": ' + "9" * 5000 + "}")}, True)
    cases["long-int-json"] = (long_int_json, "not valid JSON")  # was ValueError from int()

    def bad_deflate(p: Path) -> None:
        write_npz(p, base, compress=True)
        with zipfile.ZipFile(p) as z:
            info = z.getinfo("observations.npy")
        raw = bytearray(p.read_bytes())
        start = info.header_offset + 30 + len(info.filename)
        for i in range(start + 2, start + 12):
            raw[i] ^= 0x55
        p.write_bytes(bytes(raw))
    cases["bad-deflate"] = (bad_deflate, "observations")  # was zlib.error

    def zero_width(p: Path) -> None:
        write_npz(p, {**base, "observations": np.zeros((1, 1 << 28, 0), np.float32),
                      "actions": np.zeros((1, 1 << 28, 0), np.float32),
                      "lengths": np.array([1 << 28])}, compress=True)
    cases["zero-width"] = (zero_width, "has no features")  # the (K, L) masks would be GiBs

    def duplicate(p: Path) -> None:
        write_npz(p, base, compress=False)
        with zipfile.ZipFile(p, "a") as z, pytest.warns(UserWarning, match="Duplicate"):
            z.writestr("lengths.npy", npy_bytes(np.array([-1] * 10)))
    cases["duplicate-member"] = (duplicate, "appears twice")

    for name, (make, words) in cases.items():
        path = tmp_path / f"{name}.npz"
        make(path)
        with pytest.raises(ShardError) as err:
            load_shard(path, GRID_SPEC)
        assert str(path) in str(err.value) and words in str(err.value), (name, str(err.value))


GiB = 1 << 30


def test_shard_declared_sizes_refused_before_allocation(tmp_path: Path) -> None:
    """A header declaring TBs, or a zip declaring GiBs of uncompressed data, allocates ~nothing."""
    base = _grid_arrays()
    huge_header = tmp_path / "huge-header.npz"
    write_npz(huge_header, base, compress=False, huge={"observations": (1 << 20, 1 << 20)})
    bomb = tmp_path / "bomb.npz"  # compresses to a few KB; declares 64 MiB, over a 16 MiB limit
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in base.items():
            z.writestr(f"{k}.npy", npy_bytes(v))
        with z.open("padding.npy", "w") as f:
            f.write(npy_bytes(np.zeros(0, np.float32), (1 << 24,)))
            for _ in range(64):
                f.write(bytes(1 << 20))
    assert bomb.stat().st_size < 1 << 20
    lying = tmp_path / "lying.npz"  # the zip directory claims ~4 GiB for one member
    write_npz(lying, base, compress=False)
    raw = bytearray(lying.read_bytes())
    cd = raw.rfind(b"PK\x01\x02")  # the central directory entry of the last member
    raw[cd + 24:cd + 28] = (0xFFFFFFF0).to_bytes(4, "little")  # uncompressed size of the last entry
    lying.write_bytes(bytes(raw))
    for path, words, kw in [(huge_header, "declares shape", {}),
                            (bomb, "limit", {"max_bytes": 16 << 20}),
                            (lying, "limit", {})]:
        err, peak = traced_peak(lambda p=path, k=kw: load_shard(p, GRID_SPEC, **k))  # type: ignore[misc]
        assert isinstance(err, ShardError) and words in str(err), (path.name, err)
        assert peak < 4 << 20, (path.name, peak)


# ---------------------------------------------------------------------------------------------
# Config loading.

SETTINGS_MODELS = {"server": ServerSettings, "simulate": SimulateSettings}


def _leaves(model: type[Any]) -> list[tuple[str, ...]]:
    return [p for p, _ in leaf_fields(model)]


scalars = st.one_of(st.booleans(), st.integers(-5, 100), st.integers(), st.floats(),
                    st.text(max_size=12), st.sampled_from(["dual", "q_only", "uniform", "sa", "auto"]))
values = st.one_of(scalars, st.lists(scalars, max_size=3))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


@st.composite
def toml_docs(draw: st.DrawFn, model: type[Any]) -> str:
    """TOML text: real and made-up keys with random values, or random text."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.text(max_size=200))
    paths = draw(st.lists(st.one_of(st.sampled_from(_leaves(model)),
                                    st.tuples(st.text(max_size=6)),
                                    st.tuples(st.sampled_from(["irl", "sac", "finite"]),
                                              st.text(max_size=6))),
                          max_size=6))
    top = {p[0]: draw(values) for p in paths if len(p) == 1}
    sections: dict[str, dict[str, Any]] = {}
    for p in paths:
        if len(p) == 2 and p[0] not in top:
            sections.setdefault(p[0], {})[p[1]] = draw(values)
    lines = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in top.items()]
    for sec, kv in sections.items():
        lines.append(f"[{json.dumps(sec)}]")
        lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in kv.items()]
    return "\n".join(lines) + "\n"


@st.composite
def toml_cases(draw: st.DrawFn) -> tuple[str, str | bytes]:
    name = draw(st.sampled_from(sorted(SETTINGS_MODELS)))
    if draw(st.integers(0, 9)) == 0:
        return name, draw(st.binary(max_size=100))
    return name, draw(toml_docs(SETTINGS_MODELS[name]))


@fuzz
@given(toml_cases())
def test_toml_gives_settings_or_config_error_naming_the_file(case: tuple[str, str | bytes]) -> None:
    name, doc = case
    model = SETTINGS_MODELS[name]
    with scratch() as d:
        path = d / "run.toml"
        if isinstance(doc, bytes):
            path.write_bytes(doc)
        else:
            path.write_text(doc)
        with bounded(10):
            try:
                s = load_settings(model, None, path, environ={})
            except ConfigError as e:
                assert str(path) in str(e)
                event("refused")
                return
    assert isinstance(s, model)
    event("loaded")


@st.composite
def environments(draw: st.DrawFn) -> tuple[str, dict[str, str]]:
    name = draw(st.sampled_from(sorted(SETTINGS_MODELS)))
    leaves = _leaves(SETTINGS_MODELS[name])
    keys = draw(st.lists(st.one_of(
        st.sampled_from(leaves).map(lambda p: "FMLIRL_" + "__".join(p).upper()),
        st.text(max_size=10).map(lambda s: "FMLIRL_" + s),
        st.sampled_from(["PATH", "HOME", "FMLIRLX"])), max_size=4))
    texts = st.one_of(st.text(max_size=20), values.map(json.dumps), st.just("9" * 5000),
                      st.just("[" * 5000), st.just("1,2,x"))
    return name, {k: draw(texts) for k in keys}


@fuzz
@given(environments())
def test_env_gives_settings_or_config_error_naming_the_variable(case: tuple[str, dict[str, str]]) -> None:
    name, environ = case
    model = SETTINGS_MODELS[name]
    with bounded(10):
        try:
            s = load_settings(model, None, None, environ=environ)
        except ConfigError as e:
            named = [k for k in environ if k.startswith("FMLIRL_") and k in str(e)]
            assert named, str(e)
            event("refused")
            return
    assert isinstance(s, model)
    event("loaded")


def test_config_regressions(tmp_path: Path) -> None:
    """Inputs that crashed load_settings with other exceptions, and errors naming their source."""
    bad_utf8 = tmp_path / "bad.toml"
    bad_utf8.write_bytes(b"rounds = 3\n\xff\xfe")
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    for path, words in [(bad_utf8, "utf-8"), (deep, "nested")]:
        with pytest.raises(ConfigError, match=words) as err:  # were UnicodeDecodeError, RecursionError
            load_settings(ServerSettings, None, path, environ={})
        assert str(path) in str(err.value)
    for value in ("[" * 100_000, "9" * 5000):  # were RecursionError and ValueError
        with pytest.raises(ConfigError, match="environment variable FMLIRL_ROUNDS"):
            load_settings(ServerSettings, None, None, environ={"FMLIRL_ROUNDS": value})
    with pytest.raises(ConfigError, match="environment variable FMLIRL_rOUNDS"):  # as it was spelt
        load_settings(ServerSettings, None, None, environ={"FMLIRL_rOUNDS": "x"})
    toml = tmp_path / "ok.toml"
    toml.write_text("rounds = 0\n")
    import argparse

    flags = argparse.Namespace(**{"irl.env_steps": "-1"})
    with pytest.raises(ConfigError) as err:
        load_settings(ServerSettings, flags, toml, environ={"FMLIRL_MIN_CLIENTS": "0"})
    msg = str(err.value)
    assert f"rounds (from {toml})" in msg and "(environment variable FMLIRL_MIN_CLIENTS)" in msg
    assert "irl.env_steps (flag --irl.env-steps)" in msg


# ---------------------------------------------------------------------------------------------
# The coordinator's update path.

SP = (GRID_SPEC.kind, GRID_SPEC.obs_dim, GRID_SPEC.act_dim)
_GOOD = make_learner(GRID, [load_shard(GRID_SHARD, GRID_SPEC)], LearnerConfig(), 0).get_groups(
    ["reward", "critic"])


def shifted(by: float) -> dict[str, dict[str, torch.Tensor]]:
    return {g: {n: t + by for n, t in ts.items()} for g, ts in _GOOD.items()}


def clone(groups: dict[str, dict[str, torch.Tensor]]) -> dict[str, dict[str, torch.Tensor]]:
    return {g: {n: t.clone() for n, t in ts.items()} for g, ts in groups.items()}


def same_bits(a: dict[str, dict[str, torch.Tensor]], b: dict[str, dict[str, torch.Tensor]]) -> bool:
    return a.keys() == b.keys() and all(
        a[g].keys() == b[g].keys() and all(
            x.dtype == b[g][n].dtype and x.shape == b[g][n].shape
            and x.contiguous().view(torch.uint8).equal(b[g][n].contiguous().view(torch.uint8))
            for n, x in ts.items()) for g, ts in a.items())


def push_all(c: Coordinator, sid: str, round_: int, nonce: str,
             groups: dict[str, dict[str, torch.Tensor]]) -> None:
    for chunk in chunk_payload(serialize_groups(groups), 1024):
        c.push(sid, round_, nonce, chunk, {"irl/reward_gap": 1.0}, 1)


@st.composite
def group_variants(draw: st.DrawFn) -> dict[str, dict[str, torch.Tensor]]:
    """Client b's groups: valid (shifted), or broken in one of the ways a peer could break them."""
    g = shifted(draw(st.sampled_from([0.0, 1.0, -3.5])))
    kind = draw(st.sampled_from(["valid"] * 10 + ["nan", "inf", "shape", "dtype", "extra-tensor",
                                                 "missing-tensor", "extra-group", "missing-group",
                                                 "int", "empty"]))
    if kind in ("nan", "inf"):
        grp = draw(st.sampled_from(sorted(g)))
        t = next(iter(g[grp].values()))
        t.view(-1)[draw(st.integers(0, t.numel() - 1))] = float(kind)
    elif kind == "shape":
        g["critic"]["q"] = g["critic"]["q"][:, :4].contiguous()
    elif kind == "dtype":
        g["reward"]["theta"] = g["reward"]["theta"].float()
    elif kind == "extra-tensor":
        g["critic"]["q2"] = torch.zeros(2, dtype=torch.float64)
    elif kind == "missing-tensor":
        g["critic"] = {}
    elif kind == "extra-group":
        g["actor"] = {"w": torch.zeros(3)}
    elif kind == "missing-group":
        del g["critic"]
    elif kind == "int":
        g["reward"]["theta"] = g["reward"]["theta"].to(torch.int64)
    elif kind == "empty":
        g = {}
    return g


@st.composite
def uploads(draw: st.DrawFn) -> dict[str, Any]:
    """One upload attempt of client b: its chunks (possibly damaged) and the request fields."""
    payload = serialize_groups(draw(group_variants()))
    if draw(st.integers(0, 5)) == 0 and payload:  # damage the payload, with a matching digest
        data = bytearray(payload)
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        payload = bytes(data)
    chunks = chunk_payload(payload, draw(st.sampled_from([64, 700, 4096])))
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2]))):
        c = chunks[draw(st.integers(0, len(chunks) - 1))]
        field = draw(st.sampled_from(["index", "total", "total_size", "sha256", "data", "drop", "dup"]))
        if field == "index":
            c.index = draw(st.integers(0, 2**32 - 1))
        elif field == "total":
            c.total = draw(st.integers(0, 2**32 - 1))
        elif field == "total_size":
            c.total_size = draw(st.one_of(st.integers(0, 5000), st.integers(0, 2**64 - 1)))
        elif field == "sha256":
            c.sha256 = draw(st.binary(max_size=40))
        elif field == "data":
            c.data = draw(st.binary(max_size=800))
        elif field == "drop" and len(chunks) > 1:
            chunks.remove(c)
        elif field == "dup":
            chunks.insert(draw(st.integers(0, len(chunks))), c)
    up = {"chunks": chunks, "payload": payload, "metrics": {"irl/reward_gap": 0.5}, "steps": 1,
          "session": "b", "round": 2, "nonce": draw(st.sampled_from(["nb", "nb2"]))}
    tampered = {  # one request field at a time, in a third of the uploads
        "metrics": st.one_of(st.dictionaries(st.text(max_size=8), st.floats(), max_size=5),
                             st.just({f"m{i}": 1.0 for i in range(129)})),
        "steps": st.sampled_from([0, 2, -1, 2**40]),
        "session": st.sampled_from(["a", "nobody"]),
        "round": st.sampled_from([1, 3, 0, -1]),
        "nonce": st.sampled_from(["", "x" * 200, "na2"]),
    }
    if draw(st.integers(0, 2)) == 0:
        key = draw(st.sampled_from(sorted(tampered)))
        up[key] = draw(tampered[key])
    return up


def sums_state(c: Coordinator) -> dict[str, Any]:
    """The open round's running sums and counters, cloned."""
    rnd = c.round
    assert rnd is not None
    return {g: (m.count, clone({"r": m.result()}) if m.count else None) for g, m in rnd.sums.items()}


@fuzz
@given(st.lists(uploads(), min_size=1, max_size=3))
def test_coordinator_refuses_or_counts_and_global_model_changes_only_by_valid_updates(
        attempts: list[dict[str, Any]]) -> None:
    with scratch() as d:
        s = ServerSettings.model_validate({"run_dir": str(d / "run"), "rounds": 3, "local_steps": 1,
                                           "min_clients": 2})
        c = Coordinator(s, GRID_SPEC)
        sid = {"a": c.join("a", PROTOCOL_VERSION, 5, GRID, SP, 0).session_id,
               "b": c.join("b", PROTOCOL_VERSION, 5, GRID, SP, 1).session_id, "nobody": "nobody"}
        c.open_round()  # round 1 sets the run's spec and a non-trivial global model
        push_all(c, sid["a"], 1, "na1", shifted(0.0))
        push_all(c, sid["b"], 1, "nb1", shifted(2.0))
        c.close_round()
        c.open_round()
        push_all(c, sid["a"], 2, "na2", shifted(5.0))
        global_before, sums_before = clone(c.global_groups), sums_state(c)
        spec_before, nonces_before = json.dumps(c.state.spec), list(c.state.nonces)
        accepted: bytes | None = None
        for up in attempts:
            for chunk in up["chunks"]:
                try:
                    r = c.push(sid[up["session"]], up["round"], up["nonce"], chunk, up["metrics"],
                               up["steps"])
                except RefusedError:
                    break
                if r.complete and not r.duplicate:
                    assert accepted is None, "two updates of one client counted in one round"
                    accepted = up["payload"]
                    break
        assert same_bits(c.global_groups, global_before)  # only close_round changes it
        assert c.round is not None
        if accepted is None:
            assert sorted(c.round.arrived) == [0]
            assert sums_state(c).keys() == sums_before.keys()
            for g, (count, res) in sums_state(c).items():
                assert count == sums_before[g][0] and same_bits(res, sums_before[g][1])
            assert c.state.nonces == nonces_before
            expected = [shifted(5.0)]
        else:
            assert sorted(c.round.arrived) == [0, 1]
            valid = deserialize_groups(accepted, c.limits, c._expected_spec)  # it was a valid update
            expected = [shifted(5.0), valid]
        event("refused" if accepted is None else "counted")
        assert json.dumps(c.state.spec) == spec_before
        c.close_round()
        for g in ("reward", "critic"):
            m = RunningMean()
            for e in expected:
                m.add(e[g], 1.0)
            assert same_bits({g: c.global_groups[g]}, {g: m.result()})


def test_decode_groups_returns_the_spec_order() -> None:
    """A peer sending a group's tensors in another order no longer crashes RunningMean.add
    (which raised ValueError out of Coordinator.push, after adding earlier groups to the sums)."""
    groups = {"g": {"a": torch.zeros(2), "b": torch.ones(3)}, "h": {"c": torch.ones(1)}}
    spec = {"g": {"b": ("float32", (3,)), "a": ("float32", (2,))}, "h": {"c": ("float32", (1,))}}
    out = decode_groups(encode_groups(groups), WireLimits(), spec)
    assert list(out["g"]) == ["b", "a"]
    m = RunningMean()
    m.add({"b": torch.ones(3), "a": torch.zeros(2)}, 1.0)
    m.add(out["g"], 1.0)  # raised "update has tensors ['a', 'b'], expected ['a', 'b']" before


# ---------------------------------------------------------------------------------------------
# Declared sizes far over the (default) limits are refused before allocation.

def test_declared_sizes_refused_before_allocation(tmp_path: Path) -> None:
    limits = WireLimits()
    big_chunk = pb.PayloadChunk(index=0, total=1 << 14, total_size=1 << 40, sha256=bytes(32),
                                data=b"x" * 100)
    allowed_size = pb.PayloadChunk(index=0, total=256, total_size=limits.max_payload_bytes,
                                   sha256=bytes(32), data=b"x" * 1024)  # allowed: nothing reserved
    huge_tensor = pb.Tensor(name="t", dtype="float64", shape=[1 << 31, 1 << 31], data=b"\0" * 8)
    at_limit = pb.Tensor(name="t", dtype="float64", shape=[1 << 14, 1 << 14], data=b"\0" * 8)  # 2 GiB
    groups = pb.GroupSet(groups=[pb.Group(name="reward", tensors=[at_limit])]).SerializeToString()
    s = ServerSettings.model_validate({"run_dir": str(tmp_path / "run"), "rounds": 2, "local_steps": 1})
    c = Coordinator(s, GRID_SPEC, limits)
    sid = c.join("a", PROTOCOL_VERSION, 5, GRID, SP, 0).session_id
    c.open_round()
    cases: list[tuple[str, Callable[[], Any], type[BaseException] | None]] = [
        ("chunk of 1 TiB", lambda: Reassembler(limits).add(big_chunk), WireError),
        ("1 GiB declared, 1 KiB sent", lambda: Reassembler(limits).add(allowed_size), None),
        ("tensor of 2^62 elements", lambda: decode_tensor(huge_tensor, limits), WireError),
        ("tensor of 2 GiB, 8 bytes sent", lambda: decode_tensor(at_limit, limits), WireError),
        ("groups of 2 GiB", lambda: deserialize_groups(groups, limits), WireError),
        ("push of 1 TiB", lambda: c.push(sid, 1, "n", big_chunk, {}, 1), RefusedError),
        ("push of a 2 GiB tensor", lambda: [c.push(sid, 1, "m", ch, {}, 1)
                                            for ch in chunk_payload(groups)], RefusedError),
    ]
    for what, fn, raises in cases:
        err, peak = traced_peak(fn)
        assert (err is None) if raises is None else isinstance(err, raises), (what, err)
        assert peak < 2 << 20, (what, peak)
    assert c.round is not None and not c.round.arrived and c.global_groups == {}
