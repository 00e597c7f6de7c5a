"""Secure aggregation's arithmetic and cryptography (Bonawitz et al. 2017; SecAgg+'s sparse
neighbour graph, Bell et al. 2020): fixed-point vectors in Z_(2^64), pairwise and self masks from
X25519 agreements expanded by ChaCha20, and Shamir t-of-n shares of the mask secrets.

The server learns only the sum of the clients' (weighted, clipped, encoded) vectors:

1. every client i draws two X25519 key pairs per round, ``c`` (to encrypt its shares for the
   others) and ``s`` (its pairwise masks), and a 32-byte self-mask seed ``b_i``;
2. it secret-shares ``b_i`` and its ``s`` private key among its neighbours, t of them needed to
   reconstruct (:func:`share` / :func:`reconstruct`, over the prime field GF(2^521 - 1));
3. it sends ``y_i = x_i + PRG(b_i) + sum_{j > i} PRG(s_ij) - sum_{j < i} PRG(s_ij)`` (mod 2^64,
   :func:`mask`), ``s_ij`` the seed agreed between i and j (:func:`pair_seed`): the pairwise
   masks cancel in the sum of all clients;
4. for every client that sent ``y``, the server collects t shares of ``b`` and removes
   ``PRG(b)``; for every neighbour that dropped after the shares went out, t shares of its ``s``
   key, from which it recomputes and removes the masks it shared with the survivors
   (:func:`unmask`). A client reveals, for each peer, the share of ``b`` or of ``s``, never both.

Nothing here talks to a network. The protocol's messages and both sides of a round are in
:mod:`fmlirl.common.secagg`.
"""


from __future__ import annotations

import hashlib
import hmac
import math
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

WORD_BITS = 64
"""Z_(2^64): sums wrap modulo 2^64, numpy's uint64 arithmetic."""
PRIME = (1 << 521) - 1
"""The Mersenne prime of the Shamir field: a 256-bit secret is one element."""
SEED_BYTES = 32
SHARE_BYTES = 66
"""A Shamir share as bytes (big-endian): an element of GF(2^521 - 1)."""


class SecAggError(ValueError):
    """A secure-aggregation input is malformed, or a reconstruction cannot be carried out."""


# ---------------------------------------------------------------------------------------------
# Fixed point.

@dataclass(frozen=True)
class FixedPoint:
    """Values clipped to [-clip, clip], scaled by 2^frac_bits and rounded, as integers mod 2^64
    (two's complement). A sum of integer weights w_i times such values decodes exactly while
    ``sum w_i * clip * 2^frac_bits < 2^63`` (:meth:`capacity`)."""

    clip: float
    frac_bits: int = 24

    def __post_init__(self) -> None:
        if not (self.clip > 0 and math.isfinite(self.clip)):
            raise SecAggError(f"clip must be finite and > 0, got {self.clip}")
        if not 0 <= self.frac_bits <= 52:
            raise SecAggError(f"frac_bits must be in 0..52, got {self.frac_bits}")

    @property
    def resolution(self) -> float:
        """The step of the encoding: 2^-frac_bits."""
        return 2.0 ** -self.frac_bits

    def capacity(self) -> int:
        """The largest total weight whose weighted sum cannot overflow."""
        peak = math.ceil(self.clip * (1 << self.frac_bits))  # the largest |code| of one value
        return ((1 << (WORD_BITS - 1)) - 1) // peak

    def check(self, total_weight: int) -> None:
        if total_weight > self.capacity():
            raise SecAggError(f"a total weight of {total_weight} can overflow Z_2^64 with clip "
                              f"{self.clip:g} and {self.frac_bits} fractional bits (at most "
                              f"{self.capacity()}); lower the clip or frac_bits")

    def encode(self, x: np.ndarray, weight: int = 1) -> np.ndarray:
        """``weight * clip(x)`` in fixed point, as uint64 (``weight`` a positive integer)."""
        if weight < 1 or int(weight) != weight:
            raise SecAggError(f"weights must be positive integers, got {weight}")
        v = np.asarray(x, dtype=np.float64)
        if not np.isfinite(v).all():
            raise SecAggError("cannot encode non-finite values")
        q = np.rint(np.clip(v, -self.clip, self.clip) * (1 << self.frac_bits)).astype(np.int64)
        return (q * np.int64(weight)).astype(np.uint64)  # two's complement: wraps as it should

    def decode(self, total: np.ndarray) -> np.ndarray:
        """The sum of encoded vectors (uint64) back to floats (not divided by the weights)."""
        return np.asarray(total, dtype=np.uint64).astype(np.int64).astype(np.float64) \
            / float(1 << self.frac_bits)


def check_weights(weights: Sequence[float], fp: FixedPoint) -> list[int]:
    """The weights as integers (secure aggregation sums integer multiples), their total within
    the encoding's capacity."""
    ws = [int(w) for w in weights]
    if [float(w) for w in ws] != [float(w) for w in weights] or (ws and min(ws) < 1):
        raise SecAggError(f"secure aggregation needs positive integer weights, got {list(weights)}")
    fp.check(sum(ws))
    return ws


def split(vector: np.ndarray, sizes: Mapping[str, int]) -> dict[str, np.ndarray]:
    """``vector`` cut into consecutive pieces of ``sizes`` (in their order): the groups of one
    client's input, or of the unmasked sum, which travel and are summed as one vector."""
    out: dict[str, np.ndarray] = {}
    offset = 0
    for g, n in sizes.items():
        out[g] = vector[offset:offset + n]
        offset += n
    return out


# ---------------------------------------------------------------------------------------------
# Keys, seeds and the PRG.

@dataclass(frozen=True)
class KeyPair:
    private: X25519PrivateKey
    public: bytes
    """The raw 32-byte public key."""

    @staticmethod
    def of(private: X25519PrivateKey) -> KeyPair:
        return KeyPair(private, private.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw))

    @staticmethod
    def generate() -> KeyPair:
        return KeyPair.of(X25519PrivateKey.generate())

    def private_bytes(self) -> bytes:
        return self.private.private_bytes(serialization.Encoding.Raw,
                                          serialization.PrivateFormat.Raw,
                                          serialization.NoEncryption())

    @staticmethod
    def from_private(raw: bytes) -> KeyPair:
        if len(raw) != 32:
            raise SecAggError(f"an X25519 private key has 32 bytes, got {len(raw)}")
        return KeyPair.of(X25519PrivateKey.from_private_bytes(raw))


def check_public_key(raw: bytes, what: str) -> None:
    """Refuse (:class:`SecAggError` naming ``what``, e.g. "client 3's c key") an X25519 public
    key that cannot be agreed with: not 32 bytes, or a point of small order (0, 1, the order-8
    points, p - 1, their non-canonical encodings, with or without the high bit), with which every
    agreement is the all-zero secret that anyone can compute. Clamped X25519 scalars are
    multiples of 8, so one agreement with a fresh key finds exactly those points."""
    if len(raw) != 32:
        raise SecAggError(f"{what}: an X25519 public key has 32 bytes, got {len(raw)}")
    try:
        X25519PrivateKey.generate().exchange(X25519PublicKey.from_public_bytes(bytes(raw)))
    except ValueError:
        raise SecAggError(f"{what} is a point of small order: every key agreement with it is "
                          "the all-zero secret (a forged or broken key)") from None


def _agree(own: KeyPair, peer_public: bytes, label: bytes, context: bytes, i: int, j: int) -> bytes:
    """32 bytes that clients i and j derive alike: X25519 of their keys, then HKDF-SHA256 over
    ``label``, the round's ``context`` and the unordered pair. A key that cannot be agreed with
    raises :class:`SecAggError` naming the pair, never the library's error."""
    if len(peer_public) != 32:
        raise SecAggError(f"clients {i} and {j}: an X25519 public key has 32 bytes, got "
                          f"{len(peer_public)}")
    try:
        shared = own.private.exchange(X25519PublicKey.from_public_bytes(bytes(peer_public)))
    except ValueError:
        raise SecAggError(f"the key agreement of clients {i} and {j} failed: a public key of "
                          "small order (the all-zero secret)") from None
    lo, hi = sorted((i, j))
    info = label + b"|" + context + b"|" + lo.to_bytes(4, "big") + hi.to_bytes(4, "big")
    return HKDF(hashes.SHA256(), 32, salt=None, info=info).derive(shared)


def pair_seed(own: KeyPair, peer_public: bytes, context: bytes, i: int, j: int) -> bytes:
    """The 32-byte mask seed that clients i and j agree on, the same from either side."""
    return _agree(own, peer_public, b"fmlirl-secagg-pair", context, i, j)


def share_key(own: KeyPair, peer_public: bytes, context: bytes, i: int, j: int) -> bytes:
    """The 32-byte key that encrypts the shares client i hands to client j (and j decrypts),
    the same from either side."""
    return _agree(own, peer_public, b"fmlirl-secagg-share", context, i, j)


def prg(seed: bytes, n: int) -> np.ndarray:
    """``n`` pseudorandom uint64 words: the ChaCha20 keystream of ``seed`` (a fresh key per
    seed, so a zero nonce)."""
    if len(seed) != SEED_BYTES:
        raise SecAggError(f"a mask seed has {SEED_BYTES} bytes, got {len(seed)}")
    enc = Cipher(algorithms.ChaCha20(seed, b"\0" * 16), mode=None).encryptor()
    stream = enc.update(b"\0" * (8 * n)) + enc.finalize()
    return np.frombuffer(stream, dtype="<u8").astype(np.uint64)


def new_seed() -> bytes:
    return secrets.token_bytes(SEED_BYTES)


def advert_message(context: bytes, index: int, client_id: str, c_public: bytes,
                   s_public: bytes) -> bytes:
    """What a site signs with its long-term credential when it advertises its round keys: the
    round's context, its protocol id, its client id and both public keys, each field
    length-prefixed, so a signature holds for exactly this advert of this site in this round."""
    out = [b"fmlirl-secagg-advert-v1"]
    for f in (context, index.to_bytes(4, "big"), client_id.encode(), c_public, s_public):
        out += [len(f).to_bytes(4, "big"), bytes(f)]
    return b"".join(out)


# ---------------------------------------------------------------------------------------------
# Shamir's secret sharing over GF(PRIME).

def share(secret: bytes, ids: Sequence[int], threshold: int) -> dict[int, int]:
    """Shares of ``secret`` (at most 64 bytes) for the parties ``ids`` (distinct, >= 1): any
    ``threshold`` of them reconstruct it, fewer learn nothing."""
    if not 1 <= threshold <= len(ids):
        raise SecAggError(f"threshold {threshold} with {len(ids)} parties")
    if len(set(ids)) != len(ids) or any(x < 1 or x >= PRIME for x in ids):
        raise SecAggError("share ids must be distinct and in 1..PRIME-1")
    if len(secret) > 64:
        raise SecAggError(f"a secret of {len(secret)} bytes does not fit the field")
    coeffs = [int.from_bytes(secret, "big")] + [secrets.randbelow(PRIME) for _ in range(threshold - 1)]

    def at(x: int) -> int:
        y = 0
        for c in reversed(coeffs):
            y = (y * x + c) % PRIME
        return y

    return {x: at(x) for x in ids}


def reconstruct(shares: Mapping[int, int], threshold: int, size: int = SEED_BYTES) -> bytes:
    """The secret of ``size`` bytes from at least ``threshold`` shares (Lagrange at 0)."""
    if len(shares) < threshold:
        raise SecAggError(f"{len(shares)} shares, {threshold} needed")
    pts = list(shares.items())[:threshold]
    secret = 0
    for i, (xi, yi) in enumerate(pts):
        num, den = 1, 1
        for j, (xj, _) in enumerate(pts):
            if i != j:
                num = num * (-xj) % PRIME
                den = den * (xi - xj) % PRIME
        secret = (secret + yi * num * pow(den, -1, PRIME)) % PRIME
    if secret >= 1 << (8 * size):
        raise SecAggError("the shares do not reconstruct a secret of this size (forged or "
                          "mixed shares)")
    return secret.to_bytes(size, "big")


def share_digest(context: bytes, owner: int, holder: int, kind: str, value: int) -> bytes:
    """A tag binding a share to its round, owner, holder and kind (``b`` or ``s``), under the
    round's context: a share replayed from another round or for another party does not verify
    (:func:`check_share`). The owner publishes the tags of the shares it hands out."""
    msg = b"|".join([context, owner.to_bytes(4, "big"), holder.to_bytes(4, "big"),
                     kind.encode(), value.to_bytes(SHARE_BYTES, "big")])
    return hashlib.sha256(msg).digest()


def check_share(tag: bytes, context: bytes, owner: int, holder: int, kind: str, value: int) -> None:
    if not hmac.compare_digest(tag, share_digest(context, owner, holder, kind, value)):
        raise SecAggError(f"the {kind}-share of client {owner} held by {holder} does not match "
                          "its published tag (forged, replayed or for another round)")


# ---------------------------------------------------------------------------------------------
# Masking and unmasking.

def neighbours(ids: Sequence[int], k: int | None, context: bytes) -> dict[int, list[int]]:
    """Each client's neighbours: everyone (``k`` None or >= N - 1: SecAgg) or a k-regular-ish
    graph of the clients on a ring shuffled by the round's ``context`` (SecAgg+: each client
    masks with its k nearest on the ring, k even)."""
    ids = sorted(ids)
    n = len(ids)
    if k is None or k >= n - 1:
        return {i: [j for j in ids if j != i] for i in ids}
    if k < 2 or k % 2:
        raise SecAggError(f"the neighbour count must be even and >= 2, got {k}")
    order = sorted(ids, key=lambda i: hashlib.sha256(context + i.to_bytes(4, "big")).digest())
    pos = {c: p for p, c in enumerate(order)}
    return {i: sorted({order[(pos[i] + d) % n] for d in range(-k // 2, k // 2 + 1) if d})
            for i in ids}


def mask(x: np.ndarray, me: int, self_seed: bytes, pair_seeds: Mapping[int, bytes]) -> np.ndarray:
    """``x + PRG(b) + sum_{j > me} PRG(s_j) - sum_{j < me} PRG(s_j)`` mod 2^64."""
    y = np.asarray(x, dtype=np.uint64).copy()
    n = y.size
    y += prg(self_seed, n).reshape(y.shape)
    for j, seed in pair_seeds.items():
        if j == me:
            raise SecAggError("a client does not mask with itself")
        m = prg(seed, n).reshape(y.shape)
        if j > me:
            y += m
        else:
            y -= m
    return y


def unmask(total: np.ndarray, survivors: Sequence[int], self_seeds: Mapping[int, bytes],
           dropped_pairs: Mapping[tuple[int, int], bytes]) -> np.ndarray:
    """The sum of the survivors' inputs from the sum of their masked inputs ``total``: minus
    every survivor's self mask (``self_seeds``, reconstructed), and minus the masks each
    survivor ``i`` shared with a neighbour ``d`` that dropped (``dropped_pairs[(i, d)]``, the
    seed recomputed from d's reconstructed key), which did not cancel."""
    y = np.asarray(total, dtype=np.uint64).copy()
    n = y.size
    missing = [i for i in survivors if i not in self_seeds]
    if missing:
        raise SecAggError(f"no self-mask seed for survivors {missing}")
    for i in survivors:
        y -= prg(self_seeds[i], n).reshape(y.shape)
    for (i, d), seed in dropped_pairs.items():
        m = prg(seed, n).reshape(y.shape)
        if d > i:
            y -= m
        else:
            y += m
    return y
