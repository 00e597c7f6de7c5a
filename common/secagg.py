"""Secure aggregation's protocol (Bonawitz et al. 2017; SecAgg+'s sparse neighbour graph, Bell et
al. 2020): its messages, a client's and the server's side of one round, the run's setting, and a
model's groups coded as the vectors the protocol sums.

The server learns only the sum of the clients' (weighted, clipped, encoded) vectors; the steps
of a round, with the arithmetic and cryptography of :mod:`fmlirl.common.secagg_maths`:

1. ``Advert`` (round 0): every client i draws two X25519 key pairs per round, ``c`` (to encrypt
   its shares for the others) and ``s`` (its pairwise masks), and a 32-byte self-mask seed
   ``b_i``, and sends the public keys;
2. ``Shares`` (round 1): it secret-shares ``b_i`` and its ``s`` private key among its
   neighbours, t of them needed to reconstruct, each share encrypted to its holder;
3. the masked input (round 2): ``y_i = x_i + PRG(b_i) + sum_{j > i} PRG(s_ij) - sum_{j < i}
   PRG(s_ij)`` (mod 2^64): the pairwise masks cancel in the sum of all clients;
4. ``Reveal`` (round 3): for every client that sent ``y``, t shares of ``b``; for every neighbour
   that dropped after the shares went out, t shares of its ``s`` key, from which the server
   recomputes and removes the masks it shared with the survivors. A client reveals, for each
   peer, the share of ``b`` or of ``s``, never both.

Nothing here talks to a network: the messages are for the server and client to carry.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from pydantic import BaseModel, ConfigDict, Field

from fmlirl.common.secagg_maths import (
    PRIME,
    SEED_BYTES,
    SHARE_BYTES,
    WORD_BITS,
    FixedPoint,
    KeyPair,
    SecAggError,
    advert_message,
    check_public_key,
    check_share,
    check_weights,
    mask,
    neighbours,
    new_seed,
    pair_seed,
    prg,
    reconstruct,
    share,
    share_digest,
    share_key,
    split,
    unmask,
)

__all__ = [
    "MASKED", "PRIME", "SEED_BYTES", "SHARE_BYTES", "WORD_BITS", "Advert", "FixedPoint", "KeyPair",
    "PrivacyConfig", "Reveal", "SecAggClient", "SecAggError", "SecAggServer", "Shares",
    "Template", "advert_message", "check_public_key", "check_share", "check_weights",
    "decode_mean", "encode_update", "float_count", "mask", "neighbours", "new_seed", "pair_seed",
    "prg", "reconstruct", "run_in_memory", "secure_mean", "secure_weighted_sum", "share",
    "share_digest", "share_key", "split", "template_of", "threshold_of", "unmask",
]

# ---------------------------------------------------------------------------------------------
# One round of the protocol, both sides, as plain messages (the server and client carry them).

def _aad(context: bytes, owner: int, holder: int) -> bytes:
    return b"fmlirl-secagg|" + context + b"|" + owner.to_bytes(4, "big") + holder.to_bytes(4, "big")


@dataclass(frozen=True)
class Advert:
    """Round 0, client -> server: its public keys for this round; over the network also who
    it is and its signature of them (:func:`advert_message`) with its long-term credential."""

    index: int
    c_public: bytes
    s_public: bytes
    client_id: str = ""
    certificate: bytes = b""
    """The site's certificate (DER), whose key made ``signature``; empty: not signed."""
    signature: bytes = b""

    def message(self, context: bytes) -> bytes:
        return advert_message(context, self.index, self.client_id, self.c_public, self.s_public)

    def check_keys(self) -> None:
        """:func:`check_public_key` of both keys, naming this client."""
        check_public_key(self.c_public, f"client {self.index}'s c key")
        check_public_key(self.s_public, f"client {self.index}'s s key")


@dataclass(frozen=True)
class Shares:
    """Round 1, client -> server: for each neighbour, its shares encrypted to it (the server
    forwards them unread), and the tags of every share (the server checks revealed shares)."""

    index: int
    ciphertexts: dict[int, bytes]
    tags: dict[tuple[int, str], bytes]
    """(holder, "b" | "s") -> tag."""


@dataclass(frozen=True)
class Reveal:
    """Round 3, client -> server: the b-shares of surviving neighbours, the s-shares of dropped
    ones, never both for one owner."""

    index: int
    b_shares: dict[int, int]
    s_shares: dict[int, int]


class SecAggClient:
    """A client's side of one round: keys, shares, the masked input and its reveal."""

    def __init__(self, index: int, context: bytes, threshold: int) -> None:
        if index < 1:
            raise SecAggError("client ids are >= 1 (0 is the field's secret point)")
        self.index, self.context, self.threshold = index, context, threshold
        self.c, self.s = KeyPair.generate(), KeyPair.generate()
        self.b = new_seed()
        self.adverts: dict[int, Advert] = {}
        self.received: dict[int, tuple[int, int]] = {}
        """Owner -> (its b-share, its s-share) held by this client (decrypted)."""
        self.masked_with: list[int] = []
        self.revealed = False

    def advert(self) -> Advert:
        return Advert(self.index, self.c.public, self.s.public)

    def make_shares(self, adverts: Mapping[int, Advert], neighbours: Sequence[int]) -> Shares:
        """Share b and the s key among the neighbours and oneself; encrypt each neighbour's.
        Once per round: shares drawn again would not match those already handed out."""
        if self.adverts:
            raise SecAggError("this client has already made its shares for the round")
        for j in neighbours:
            if j == self.index or j not in adverts:
                raise SecAggError(f"neighbour {j}: itself, or no keys for it")
            adverts[j].check_keys()
        self.adverts = {j: adverts[j] for j in neighbours}
        holders = sorted({*neighbours, self.index})
        if len(holders) < self.threshold:
            raise SecAggError(f"{len(holders)} holders for a threshold of {self.threshold}")
        bs = share(self.b, holders, self.threshold)
        ss = share(self.s.private_bytes(), holders, self.threshold)
        cts: dict[int, bytes] = {}
        tags: dict[tuple[int, str], bytes] = {}
        for j in holders:
            tags[(j, "b")] = share_digest(self.context, self.index, j, "b", bs[j])
            tags[(j, "s")] = share_digest(self.context, self.index, j, "s", ss[j])
            if j == self.index:
                self.received[self.index] = (bs[j], ss[j])
                continue
            key = share_key(self.c, adverts[j].c_public, self.context, self.index, j)
            plain = bs[j].to_bytes(SHARE_BYTES, "big") + ss[j].to_bytes(SHARE_BYTES, "big")
            cts[j] = ChaCha20Poly1305(key).encrypt(b"\0" * 12, plain,
                                                   _aad(self.context, self.index, j))
        return Shares(self.index, cts, tags)

    def masked_input(self, x: np.ndarray, ciphertexts: Mapping[int, bytes]) -> np.ndarray:
        """Decrypt the shares the neighbours sent (those that completed round 1) and mask x
        with them and the self mask."""
        for i, ct in ciphertexts.items():
            if i not in self.adverts:
                raise SecAggError(f"shares from client {i}, not a neighbour")
            key = share_key(self.c, self.adverts[i].c_public, self.context, i, self.index)
            try:
                plain = ChaCha20Poly1305(key).decrypt(b"\0" * 12, ct, _aad(self.context, i, self.index))
            except InvalidTag:
                raise SecAggError(f"the shares of client {i} do not decrypt (forged, replayed or "
                                  "for another round)") from None
            self.received[i] = (int.from_bytes(plain[:SHARE_BYTES], "big"),
                                int.from_bytes(plain[SHARE_BYTES:], "big"))
        self.masked_with = sorted(ciphertexts)
        seeds = {i: pair_seed(self.s, self.adverts[i].s_public, self.context, self.index, i)
                 for i in self.masked_with}
        return mask(x, self.index, self.b, seeds)

    def reveal(self, survivors: Sequence[int]) -> Reveal:
        """Round 3: b-shares of the survivors, s-shares of those that masked with us but sent
        no input. Refuses a survivor set below the threshold, and a second reveal."""
        if self.revealed:
            raise SecAggError("this client has already revealed its shares for the round")
        alive = set(survivors)
        if len(alive) < self.threshold:
            raise SecAggError(f"{len(alive)} survivors, below the threshold {self.threshold}")
        self.revealed = True
        owners = [*self.masked_with, self.index]
        return Reveal(self.index,
                      {o: self.received[o][0] for o in owners if o in alive},
                      {o: self.received[o][1] for o in owners if o not in alive})


class SecAggServer:
    """The server's side of one round: it forwards, collects and unmasks, and learns only the
    sum of the survivors' inputs."""

    def __init__(self, context: bytes, threshold: int, neighbour_count: int | None = None) -> None:
        self.context, self.threshold, self.k = context, threshold, neighbour_count
        self.adverts: dict[int, Advert] = {}
        self.graph: dict[int, list[int]] = {}
        self.shares: dict[int, Shares] = {}
        self.inputs: dict[int, np.ndarray] = {}
        self.reveals: dict[int, Reveal] = {}
        self.length: int | None = None

    def add_advert(self, a: Advert) -> None:
        if a.index in self.adverts:
            raise SecAggError(f"client {a.index} advertised twice")
        a.check_keys()
        self.adverts[a.index] = a

    def neighbours(self) -> dict[int, list[int]]:
        self.graph = neighbours(sorted(self.adverts), self.k, self.context)
        return self.graph

    def add_shares(self, s: Shares) -> None:
        if s.index not in self.graph:
            raise SecAggError(f"client {s.index} is not in the round")
        if s.index in self.shares:
            raise SecAggError(f"client {s.index} sent its shares twice")
        want = set(self.graph[s.index])
        if set(s.ciphertexts) != want:
            raise SecAggError(f"client {s.index} sent shares for {sorted(s.ciphertexts)}, its "
                              f"neighbours are {sorted(want)}")
        holders = {*want, s.index}
        if set(s.tags) != {(j, k) for j in holders for k in ("b", "s")}:
            raise SecAggError(f"client {s.index}: share tags do not cover its holders")
        self.shares[s.index] = s

    def ciphertexts_for(self, j: int) -> dict[int, bytes]:
        """What client j receives in round 2: the shares its neighbours sent it."""
        return {i: sh.ciphertexts[j] for i, sh in self.shares.items() if j in sh.ciphertexts}

    def add_input(self, index: int, y: np.ndarray) -> None:
        y = np.asarray(y)
        if index not in self.shares:
            raise SecAggError(f"client {index} sends an input but no shares")
        if index in self.inputs:
            raise SecAggError(f"client {index} sent its masked input twice")
        if y.dtype != np.uint64 or y.ndim != 1:
            raise SecAggError(f"client {index}: a masked input is a flat uint64 vector")
        if self.length is None:
            self.length = y.size
        elif y.size != self.length:
            raise SecAggError(f"client {index}: masked input of {y.size} words, the round's "
                              f"have {self.length}")
        self.inputs[index] = y

    def survivors(self) -> list[int]:
        s = sorted(self.inputs)
        if len(s) < self.threshold:
            raise SecAggError(f"{len(s)} masked inputs, the threshold is {self.threshold}: the "
                              "round cannot be unmasked")
        return s

    def add_reveal(self, r: Reveal) -> None:
        alive = set(self.inputs)
        if r.index not in alive:
            raise SecAggError(f"client {r.index} reveals but sent no input")
        if r.index in self.reveals:
            raise SecAggError(f"client {r.index} revealed twice")
        if set(r.b_shares) & set(r.s_shares):
            raise SecAggError(f"client {r.index} revealed both shares of one client")
        if set(r.b_shares) - alive or set(r.s_shares) & alive:
            raise SecAggError(f"client {r.index}: b-shares only of survivors, s-shares only of "
                              "dropped clients")
        for kind, got in (("b", r.b_shares), ("s", r.s_shares)):
            for owner, value in got.items():
                sh = self.shares.get(owner)
                tag = sh.tags.get((r.index, kind)) if sh is not None else None
                if tag is None:
                    raise SecAggError(f"client {r.index} holds no {kind}-share of client {owner}")
                check_share(tag, self.context, owner, r.index, kind, value)
        self.reveals[r.index] = r

    def result(self) -> np.ndarray:
        """The sum of the survivors' inputs, mod 2^64."""
        alive = self.survivors()
        if self.length is None:
            raise SecAggError("no inputs")
        total = np.zeros(self.length, dtype=np.uint64)
        for i in alive:
            total += self.inputs[i]
        b_shares: dict[int, dict[int, int]] = {}
        s_shares: dict[int, dict[int, int]] = {}
        for r in self.reveals.values():
            for o, v in r.b_shares.items():
                b_shares.setdefault(o, {})[r.index] = v
            for o, v in r.s_shares.items():
                s_shares.setdefault(o, {})[r.index] = v
        def rebuild(kind: str, owner: int, got: Mapping[int, int]) -> bytes:
            try:
                return reconstruct(got, self.threshold)
            except SecAggError as e:
                raise SecAggError(f"client {owner}'s {kind}: {e}; the round cannot be unmasked "
                                  "(too many of its neighbours dropped or did not reveal)") from None

        seeds = {i: rebuild("self-mask seed", i, b_shares.get(i, {})) for i in alive}
        dropped = [d for d in self.shares if d not in self.inputs]
        pairs: dict[tuple[int, int], bytes] = {}
        for d in dropped:
            key = KeyPair.from_private(rebuild("mask key", d, s_shares.get(d, {})))
            if key.public != self.adverts[d].s_public:
                raise SecAggError(f"the s-shares of client {d} do not reconstruct its key")
            for i in alive:
                # i masked with d iff d's shares reached i (d completed round 1) and they are
                # neighbours
                if d in self.graph.get(i, []):
                    pairs[(i, d)] = pair_seed(key, self.adverts[i].s_public, self.context, d, i)
        return unmask(total, alive, seeds, pairs)


# ---------------------------------------------------------------------------------------------
# The run's setting, and a whole round in one process (fml simulate).

class PrivacyConfig(BaseModel):
    """Privacy of the clients' updates (issue 14). ``secure_aggregation``: the server learns only
    the weighted sum of each group's updates (SecAgg, or SecAgg+ with ``secagg_neighbours``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    secure_aggregation: bool = Field(False, description="mask every update so that the server "
                                     "learns only each group's weighted sum")
    secagg_clip: float = Field(1024.0, gt=0, description="bound on every coded coordinate (the "
                               "delta from the round's model; the values in round 1): a larger "
                               "one is refused, not clipped")
    secagg_frac_bits: int = Field(24, ge=0, le=52, description="fixed-point fractional bits: the "
                                  "sum's resolution is 2^-bits")
    secagg_neighbours: int = Field(0, ge=0, description="SecAgg+: masks with this many "
                                   "neighbours (even); 0 = every other client")
    secagg_threshold: float = Field(0.5, gt=0, le=1, description="fraction of a client's share "
                                    "holders (its neighbours and itself) needed to unmask it")
    dp_epsilon: float = Field(0.0, ge=0, description="differential privacy of each client's "
                              "demonstrations: the run's target epsilon (0 = off); the noise "
                              "multiplier of dp.* is calibrated to it before the run starts")
    dp_delta: float = Field(1e-5, gt=0, lt=1, description="the target's delta")
    dp_accountant: Literal["rdp", "pld"] = Field("rdp", description="dp-accounting's RDP or "
                                                 "PLD accountant")


def threshold_of(config: PrivacyConfig, clients: int) -> int:
    """The Shamir threshold: the configured fraction of a client's holders, at least 2 (where
    there are 2), at most all of them."""
    k = config.secagg_neighbours
    holders = clients if not k or k >= clients - 1 else k + 1
    return max(min(2, holders), min(holders, math.ceil(config.secagg_threshold * holders)))


def run_in_memory(vectors: Mapping[int, np.ndarray], context: bytes, threshold: int,
                  neighbour_count: int | None = None, drop_after_shares: Collection[int] = (),
                  drop_after_input: Collection[int] = ()) -> tuple[np.ndarray, list[int]]:
    """One whole round of this module's protocol in memory: client ``i`` (>= 1) masks
    ``vectors[i]`` (uint64, already fixed-point and weighted); those in ``drop_after_shares``
    send no input, those in ``drop_after_input`` do not reveal. Returns the server's unmasked
    sum of the survivors' inputs and the survivors. What a networked run will do over the wire."""
    server = SecAggServer(context, threshold, neighbour_count)
    clients = {i: SecAggClient(i, context, threshold) for i in sorted(vectors)}
    for c in clients.values():
        server.add_advert(c.advert())
    graph = server.neighbours()
    for i, c in clients.items():
        server.add_shares(c.make_shares(server.adverts, graph[i]))
    for i, c in clients.items():
        if i not in drop_after_shares:
            server.add_input(i, c.masked_input(vectors[i], server.ciphertexts_for(i)))
    survivors = server.survivors()
    for i in survivors:
        if i not in drop_after_input:
            server.add_reveal(clients[i].reveal(survivors))
    return server.result(), survivors


def secure_weighted_sum(vectors: Mapping[int, np.ndarray], config: PrivacyConfig,
                        context: bytes) -> np.ndarray:
    """:func:`run_in_memory` with the run's threshold and neighbours (``fml simulate``)."""
    return run_in_memory(vectors, context, threshold_of(config, len(vectors)),
                         config.secagg_neighbours or None)[0]


Template = Mapping[str, Mapping[str, tuple[torch.dtype, Sequence[int]]]]
"""What a set of groups looks like: group -> tensor name -> (torch dtype, shape), in order."""
MASKED = "#masked"
"""The one tensor of a group's masked update on the wire: its floating coordinates, fixed point
and masked, as int64 words (the integer tensors travel beside it in the clear)."""


def template_of(groups: Mapping[str, Mapping[str, torch.Tensor]],
                names: Sequence[str]) -> dict[str, dict[str, tuple[torch.dtype, tuple[int, ...]]]]:
    return {g: {n: (t.dtype, tuple(t.shape)) for n, t in groups[g].items()} for g in names}


def float_count(template: Template, group: str) -> int:
    """Coordinates of ``group`` that secure aggregation sums: its floating tensors'."""
    return sum(math.prod(sh) for d, sh in template[group].values() if d.is_floating_point)


def encode_update(groups: Mapping[str, Mapping[str, torch.Tensor]], names: Sequence[str],
                  reference: Mapping[str, Mapping[str, torch.Tensor]] | None, weight: int,
                  config: PrivacyConfig, clip_norm: float = 0.0, who: str = "this client",
                  ) -> dict[str, np.ndarray]:
    """What one client contributes to each group's secure sum, before masking: ``weight *
    (x - reference)`` (the values when ``reference`` is None or lacks the group) over the
    group's floating tensors in order, in fixed point (uint64). With ``clip_norm`` > 0 the
    delta's norm is clipped to it first (rounds with a reference only). A coordinate beyond
    ``secagg_clip`` is refused (:class:`SecAggError`, naming ``who`` and the group), never
    clipped silently."""
    fp = FixedPoint(config.secagg_clip, config.secagg_frac_bits)
    out: dict[str, np.ndarray] = {}
    for g in names:
        ref = reference.get(g) if reference else None
        deltas = {n: t.detach().to(torch.float64)
                  - (ref[n].detach().to(torch.float64) if ref is not None else 0.0)
                  for n, t in groups[g].items() if t.is_floating_point()}
        if clip_norm > 0 and ref is not None:
            norm = math.sqrt(sum(float((d * d).sum()) for d in deltas.values()))
            if norm > clip_norm:
                deltas = {n: d * (clip_norm / norm) for n, d in deltas.items()}
        flat = (torch.cat([d.reshape(-1) for d in deltas.values()]).numpy() if deltas
                else np.zeros(0))
        peak = float(np.abs(flat).max()) if flat.size else 0.0
        if peak > config.secagg_clip:
            raise SecAggError(f"{who}, group {g!r}: a coded coordinate is {peak:.4g}, beyond "
                              f"privacy.secagg_clip = {config.secagg_clip:g}; raise it")
        out[g] = fp.encode(flat, weight)
    return out


def decode_mean(totals: Mapping[str, np.ndarray], total_weight: int, template: Template,
                ints: Mapping[str, Mapping[str, torch.Tensor]],
                reference: Mapping[str, Mapping[str, torch.Tensor]] | None,
                config: PrivacyConfig) -> dict[str, dict[str, torch.Tensor]]:
    """Each group's weighted mean from the unmasked sums of :func:`encode_update`'s vectors
    (``totals``) and the clients' total weight: the decoded sum over the total, plus the
    reference where the deltas were coded, cast to the template's dtypes; integer tensors
    from ``ints`` (they must agree between clients and travel in the clear)."""
    fp = FixedPoint(config.secagg_clip, config.secagg_frac_bits)
    out: dict[str, dict[str, torch.Tensor]] = {}
    for g, spec in template.items():
        want = float_count(template, g)
        total = np.asarray(totals[g])
        if total.size != want:
            raise SecAggError(f"group {g!r}: a sum of {total.size} coordinates, the group has {want}")
        mean = torch.from_numpy(fp.decode(total) / float(total_weight))
        ref = reference.get(g) if reference else None
        group: dict[str, torch.Tensor] = {}
        offset = 0
        for n, (dtype, shape) in spec.items():
            if not dtype.is_floating_point:
                group[n] = ints[g][n].clone()
                continue
            size = math.prod(shape)
            part = mean[offset:offset + size].reshape(tuple(shape))
            offset += size
            if ref is not None:
                part = part + ref[n].detach().to(torch.float64)
            group[n] = part.to(dtype)
        out[g] = group
    return out


def secure_mean(client_groups: Sequence[Mapping[str, Mapping[str, torch.Tensor]]],
                weights: Sequence[float], names: Sequence[str],
                reference: Mapping[str, Mapping[str, torch.Tensor]] | None,
                config: PrivacyConfig, context: bytes, clip_norm: float = 0.0,
                ) -> dict[str, dict[str, torch.Tensor]]:
    """Each group's weighted mean computed through secure aggregation (in memory): client i
    contributes :func:`encode_update` of its groups, the whole protocol runs once per group,
    and the server decodes only the masked sums (:func:`decode_mean`); what ``fml-server``
    computes from the same updates over the network.

    Equals the plain weighted mean (:func:`fmlirl.common.aggregation.aggregate`) to the
    encoding's resolution, 2^-secagg_frac_bits per coordinate. ``weights`` must be integers
    (:func:`~fmlirl.common.aggregation.aggregation_weights`). A coordinate beyond
    ``secagg_clip`` is refused (:class:`SecAggError`), never clipped silently.
    """
    ws = check_weights(weights, FixedPoint(config.secagg_clip, config.secagg_frac_bits))
    template = template_of(client_groups[0], names)
    ints: dict[str, dict[str, torch.Tensor]] = {}
    for g in names:
        ints[g] = {n: t for n, t in client_groups[0][g].items() if not t.is_floating_point()}
        for n, t in ints[g].items():
            if not all(torch.equal(cg[g][n], t) for cg in client_groups):
                raise SecAggError(f"group {g!r}: integer tensor {n!r} differs between clients")
    coded = [encode_update(cg, names, reference, ws[i], config, clip_norm, f"client {i}")
             for i, cg in enumerate(client_groups)]
    totals = {g: secure_weighted_sum({i + 1: c[g] for i, c in enumerate(coded)}, config,
                                     context + b"|" + g.encode())
              for g in names}
    return decode_mean(totals, sum(ws), template, ints, reference, config)
