"""Protobuf stops at the servicer: the coordinator and its parts (the round, the registry, the
upload assembler, secure aggregation's round state, the ops view) import none of it and take
plain fields, which the servicer converts to and from the messages without changing them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from fmlirl.common.secagg import Advert
from fmlirl.common.wire import (
    PROTOCOL_VERSION,
    Chunk,
    chunk_groups,
    chunk_message,
    chunk_payload,
    cut_payload,
    serialize_groups,
)
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.secround import Step, StepReply
from fmlirl.server.service import secagg_reply, step_request
from tests.server.conftest import Grid

SERVER = Path(__file__).resolve().parents[2] / "server"
PLAIN = ("coordinator", "rounds", "registry", "uploads", "secround", "spec", "opsview",
         "refusals", "report", "checkpoint", "settings", "gate")
"""Server modules that must not import protobuf (service.py is the edge)."""


def imports_of(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


@pytest.mark.parametrize("name", PLAIN)
def test_the_round_side_imports_no_protobuf(name: str) -> None:
    bad = {m for m in imports_of(SERVER / f"{name}.py")
           if m.startswith(("google.protobuf", "fmlirl.proto")) or "federation_pb2" in m}
    assert not bad, f"server/{name}.py imports {sorted(bad)}"


@pytest.mark.parametrize("module", ["fmlirl.server.registry", "fmlirl.server.uploads",
                                    "fmlirl.server.secround", "fmlirl.common.wire_chunks"])
def test_the_registry_uploads_and_secure_rounds_do_not_even_load_protobuf(module: str) -> None:
    code = f"import sys, {module}; sys.exit('google.protobuf' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120, check=False).returncode == 0


def test_every_server_module_is_at_most_about_500_lines() -> None:
    for path in [*SERVER.glob("*.py"), *(SERVER.parent / "common").glob("*.py")]:
        assert len(path.read_text().splitlines()) <= 520, path


def test_the_steps_are_numbered_as_the_protocol() -> None:
    assert {s.name: int(s) for s in Step} == {
        "UNSPECIFIED": pb.SECAGG_STEP_UNSPECIFIED, "ADVERTISE": pb.SECAGG_ADVERTISE,
        "SHARE": pb.SECAGG_SHARE, "REVEAL": pb.SECAGG_REVEAL}


def test_secagg_messages_convert_without_loss() -> None:
    req = pb.SecAggRequest(
        session_id="s", round=3, step=pb.SECAGG_SHARE, wait_timeout_ms=5,
        keys=pb.SecAggKeys(index=2, c_public=b"c" * 32, s_public=b"s" * 32),
        ciphertexts=[pb.SecAggCiphertext(peer=1, data=b"x"), pb.SecAggCiphertext(peer=1, data=b"y")],
        tags=[pb.SecAggTag(holder=1, kind="b", digest=b"d")], poll=True,
        b_shares=[pb.SecAggShareValue(owner=4, value=b"v")],
        s_shares=[pb.SecAggShareValue(owner=5, value=b"w")])
    plain = step_request(req)
    assert plain.step == Step.SHARE and plain.keys == Advert(2, b"c" * 32, b"s" * 32)
    assert plain.ciphertexts == [(1, b"x"), (1, b"y")]  # duplicates kept: the round refuses them
    assert plain.tags == [(1, "b", b"d")] and plain.poll
    assert (plain.b_shares, plain.s_shares) == ([(4, b"v")], [(5, b"w")])
    assert step_request(pb.SecAggRequest(step=7)).step == 7  # an unknown step, as sent
    assert step_request(pb.SecAggRequest()).keys == Advert(0, b"", b"")
    reply = StepReply(ready=True, threshold=2, weight=3,
                      neighbours=[Advert(1, b"a" * 32, b"b" * 32)], ciphertexts=[(1, b"z")],
                      survivors=[1, 2])
    assert secagg_reply(reply) == pb.SecAggReply(
        ready=True, threshold=2, weight=3,
        neighbours=[pb.SecAggKeys(index=1, c_public=b"a" * 32, s_public=b"b" * 32)],
        ciphertexts=[pb.SecAggCiphertext(peer=1, data=b"z")], survivors=[1, 2])
    assert secagg_reply(StepReply(abandoned=True, reason="r")).SerializeToString() == \
        pb.SecAggReply(abandoned=True, reason="r").SerializeToString()


def test_chunks_are_plain_fields_and_the_same_bytes_as_messages() -> None:
    payload = bytes(range(256)) * 40
    plain = cut_payload(payload, 1000)
    msgs = [pb.PayloadChunk.FromString(m.SerializeToString()) for m in chunk_payload(payload, 1000)]
    assert [chunk_message(c) for c in plain] == msgs
    assert [Chunk.of(m) for m in msgs] == plain


def test_a_push_of_plain_chunks_equals_a_push_of_messages(grid: Grid, tmp_path: Path) -> None:
    groups = grid.groups()
    results = []
    for k, plain in enumerate((False, True)):
        c = Coordinator(grid.settings(tmp_path / str(k), min_clients=1, rounds=1), grid.space)
        sid = c.join("a", PROTOCOL_VERSION, 5, grid.env, grid.sp, 0).session_id
        c.open_round()
        chunks = (cut_payload(serialize_groups(groups), 4096) if plain
                  else chunk_groups(groups, 4096))
        for ch in chunks:
            last = c.push(sid, 1, "n", ch, {"irl/reward_gap": 1.0}, 1)
        assert last.complete
        row = c.close_round()
        results.append((row["bytes_in"], {g: {n: t.tolist() for n, t in ts.items()}
                                          for g, ts in c.global_groups.items()}))
    assert results[0] == results[1]
