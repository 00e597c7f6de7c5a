"""The learned reward on disk and in the user's hands: one self-describing safetensors file.

Every writer (``fml simulate``, ``fml-server``, the demo through the server) saves a run's reward
with :func:`save_reward`: the reward group's tensors as they are (``reward`` of the learner's
groups, never pickled) and, under the metadata key ``"fmlirl"``, one JSON document with all that
is needed to evaluate it (:func:`reward_metadata`; the fields are listed in docs/reward.md).
:func:`load_reward` reads it back as a :class:`LearnedReward` (batched ``reward(obs, act)`` on
numpy or torch, and imitation's ``RewardFn`` signature); :class:`RewardWrapper` puts it into a
gymnasium env. Saving happens after learning and reads nothing the learner would use.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch import Tensor

from fmlirl.common.aggregation import AggregateMode, groups_for_mode
from fmlirl.common.shards import SpaceSpec
from fmlirl.common.tensors import save_tensors
from fmlirl.irl.baselines import DISC_CLAMP, Discriminator, gail_reward
from fmlirl.irl.config import RunSettings
from fmlirl.irl.continuous import RewardNet
from fmlirl.irl.device import on_cpu
from fmlirl.irl.factory import space_spec
from fmlirl.irl.finite import default_gamma, default_reward
from fmlirl.irl.mdp import make_mdp
from fmlirl.irl.sac import normalise_action

METADATA_KEY = "fmlirl"
FORMAT = "fmlirl.reward"
VERSION = 1
"""The version of the metadata document; a file without it (or of another version) is refused."""

ACTION_NORMALISATION = "a_norm = clip(2 (a - low) / (high - low) - 1, -1, 1)"
REWARD_NET_METHODS = ("mlirl", "fkl", "rkl", "js")
"""Continuous methods whose reward is the reward MLP of irl/continuous.py (f-IRL's too)."""


class RewardFileError(ValueError):
    """A reward file that cannot be evaluated as asked: written by an older fmlirl, of another
    kind, or whose tensors do not match its metadata. The message names the file."""


class RewardSpaceError(ValueError):
    """An env whose spaces do not match a learned reward's metadata."""


# -- writing ---------------------------------------------------------------------------------

def model_of(settings: RunSettings, clients: int, client: int = 0) -> str:
    """Which model a run's reward is: ``global`` (the aggregated reward every client holds),
    ``centralized`` (one learner on all shards) or ``client <i>`` (client i's own reward, when
    the run does not aggregate it or has one client)."""
    if settings.aggregate is AggregateMode.CENTRALIZED:
        return "centralized"
    if clients > 1 and "reward" in groups_for_mode(settings.aggregate, ("reward",)):
        return "global"
    return f"client {client}"


def reward_metadata(settings: RunSettings, space: SpaceSpec, *, round_: int, model: str,
                    run_id: str | None = None) -> dict[str, Any]:
    """The ``"fmlirl"`` metadata document of a run's reward (docs/reward.md, "The metadata")."""
    cfg = settings.learner()
    provenance = {"run_id": run_id, "round": int(round_), "aggregate": settings.aggregate.value,
                  "model": model, "seed": settings.seed, "preset": settings.preset,
                  "weighting": settings.weighting.value}
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "kind": space.kind,
                           "env_id": space.env_id}
    if space.kind == "finite":
        kind = default_reward(space.env_id) if cfg.finite.reward == "auto" else cfg.finite.reward
        phi = make_mdp(space.env_id).reward_features(kind)
        doc.update({
            "method": "mlirl", "n_states": space.obs_dim, "n_actions": space.act_dim,
            "reward": kind, "features_dim": int(phi.shape[2]),
            "features_sha256": _features_hash(phi),
            "gamma": cfg.finite.gamma if cfg.finite.gamma is not None else default_gamma(space.env_id),
            "input": "r(s, a) = phi(s, a) . theta, s and a integers",
        })
    else:
        irl = cfg.irl
        doc.update({
            "method": irl.method, "obs_dim": space.obs_dim, "act_dim": space.act_dim,
            "action_low": list(space.action_low or ()), "action_high": list(space.action_high or ()),
            "action_normalisation": ACTION_NORMALISATION,
            "gamma": cfg.sac.gamma, "discount_reward": irl.discount_reward,
        })
        if irl.method in REWARD_NET_METHODS:
            doc.update({"input": irl.reward_input, "network": {
                "type": "mlp", "hidden": list(irl.reward_hidden), "activation": "relu",
                "clamp": irl.reward_clamp,
                **({"absorbing": irl.absorbing_reward} if irl.terminations == "absorbing" else {})},
                "terminations": irl.terminations})
        elif irl.method == "gail":
            doc.update({"input": "s", "network": {
                "type": "gail_discriminator", "hidden": irl.disc_hidden, "logit_clamp": DISC_CLAMP,
                "output": irl.gail_reward, "scale": irl.gail_reward_scale},
                "terminations": "literal"})
        else:  # bc learns a policy, no reward
            doc.update({"input": None, "network": None, "terminations": "literal"})
    doc["provenance"] = provenance
    return doc


def save_reward(path: str | Path, reward: Mapping[str, Tensor], settings: RunSettings, *,
                round_: int, model: str, run_id: str | None = None,
                space: SpaceSpec | None = None) -> dict[str, Any]:
    """Write a run's reward group ``reward`` to ``path`` (atomically, safetensors) with its
    :func:`reward_metadata`; the one writer of every reward file. ``space`` defaults to the
    env's (:func:`fmlirl.irl.factory.space_spec`). Returns the metadata document."""
    if space is None:
        space = space_spec(settings.env)
    doc = reward_metadata(settings, space, round_=round_, model=model, run_id=run_id)
    # env_id and aggregate as plain keys too: what files before format 1 had
    save_tensors(path, reward, {METADATA_KEY: json.dumps(doc), "env_id": settings.env,
                                "aggregate": settings.aggregate.value})
    return doc


def _features_hash(phi: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(phi, dtype=np.float64).tobytes()).hexdigest()


# -- reading ---------------------------------------------------------------------------------

def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``"fmlirl"`` metadata document of a reward file (no tensor is read)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such reward file")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = f.metadata() or {}
    except Exception as e:  # not a safetensors file at all
        raise RewardFileError(f"{path}: not a safetensors reward file ({e})") from e
    if METADATA_KEY not in raw:
        raise RewardFileError(
            f"{path}: no {METADATA_KEY!r} metadata: written before reward format {VERSION} "
            f"(metadata keys {sorted(raw)}); it holds only the weights, rerun to get a file "
            "that load_reward reads")
    try:
        doc = json.loads(raw[METADATA_KEY])
    except json.JSONDecodeError as e:
        raise RewardFileError(f"{path}: the {METADATA_KEY!r} metadata is not JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise RewardFileError(f"{path}: the {METADATA_KEY!r} metadata is not a {FORMAT} document")
    if doc.get("version") != VERSION:
        raise RewardFileError(f"{path}: reward format version {doc.get('version')!r}; this fmlirl "
                              f"reads version {VERSION}")
    return doc


def load_reward(path: str | Path, kind: str | None = None) -> LearnedReward:
    """The learned reward of a run's ``reward.safetensors`` (or ``reward_client<i>``); with
    ``kind`` (``continuous`` or ``finite``) a file of the other kind is refused. Safetensors
    only, never unpickled. Raises :class:`RewardFileError` (a ValueError naming the file)."""
    path = Path(path)
    doc = read_metadata(path)
    if doc.get("kind") not in ("continuous", "finite"):
        raise RewardFileError(f"{path}: unknown reward kind {doc.get('kind')!r}")
    if kind is not None and doc["kind"] != kind:
        raise RewardFileError(f"{path}: a {doc['kind']} reward ({doc.get('env_id')}), not a {kind} one")
    if doc.get("network", True) is None:
        raise RewardFileError(f"{path}: method {doc.get('method')!r} learns no reward")
    return LearnedReward(path, doc, load_file(str(path)))


class LearnedReward:
    """A run's learned reward, evaluated as the learner did: ``reward(obs, act)`` for a batch
    (numpy in, numpy out; torch in, torch out). Continuous: ``obs`` (..., obs_dim), ``act``
    (..., act_dim) in the env's own units (normalised here; ignored for ``input`` s), r of the
    observation BEFORE the action; finite: integer states and actions (...). ``metadata`` is the
    file's document."""

    def __init__(self, path: Path, metadata: dict[str, Any], tensors: dict[str, Tensor]) -> None:
        self.path, self.metadata = path, metadata
        self.kind: str = metadata.get("kind", "")
        self.env_id: str = metadata.get("env_id", "")
        try:
            if self.kind == "finite":
                self._init_finite(tensors)
            else:
                self._init_continuous(tensors)
        except (KeyError, TypeError) as e:
            raise RewardFileError(f"{path}: metadata field missing or malformed: {e}") from e

    def __repr__(self) -> str:
        return (f"LearnedReward({str(self.path)!r}, kind={self.kind}, env_id={self.env_id}, "
                f"method={self.metadata.get('method')})")

    def _expect(self, tensors: Mapping[str, Tensor], shapes: Mapping[str, tuple[int, ...]]) -> None:
        got = {k: tuple(v.shape) for k, v in tensors.items()}
        if got != dict(shapes):
            raise RewardFileError(f"{self.path}: tensors {got} do not match the metadata's "
                                  f"{dict(shapes)}")

    # finite MDPs: r(s, a) = phi(s, a) . theta
    def _init_finite(self, tensors: Mapping[str, Tensor]) -> None:
        md = self.metadata
        S, A, d = int(md["n_states"]), int(md["n_actions"]), int(md["features_dim"])
        self._expect(tensors, {"theta": (d,)})
        kind = md["reward"]
        try:  # rebuilt from the env id, and checked against the hash below
            phi = make_mdp(self.env_id).reward_features(kind)
        except ValueError as e:
            raise RewardFileError(f"{self.path}: unknown finite reward {kind!r} ({e})") from None
        if phi.shape != (S, A, d) or _features_hash(phi) != md["features_sha256"]:
            raise RewardFileError(f"{self.path}: the features of {self.env_id} ({kind}, "
                                  f"{phi.shape}) are not the ones this reward was learned on")
        self.theta = tensors["theta"].to(torch.float64).numpy()
        self.table: np.ndarray = phi @ self.theta
        """r(s, a) for every state and action, (S, A) float64."""
        self.obs_dim, self.act_dim = S, A

    # continuous control: the reward MLP (or GAIL's discriminator)
    def _init_continuous(self, tensors: Mapping[str, Tensor]) -> None:
        md = self.metadata
        self.obs_dim, self.act_dim = int(md["obs_dim"]), int(md["act_dim"])
        self.low = np.asarray(md["action_low"], dtype=np.float64)
        self.high = np.asarray(md["action_high"], dtype=np.float64)
        if self.low.shape != (self.act_dim,) or self.high.shape != (self.act_dim,):
            raise RewardFileError(f"{self.path}: action_low/high do not have act_dim "
                                  f"{self.act_dim} entries")
        net = md["network"]
        self.input: str = md["input"]
        in_dim = self.obs_dim + (self.act_dim if self.input == "sa" else 0)
        self.r_abs: float | None = None
        with on_cpu():  # a loaded reward computes on the CPU, whatever torch's default device
            if net["type"] == "mlp":
                hidden = [int(h) for h in net["hidden"]]
                absorbing = md["terminations"] == "absorbing"
                kind = net.get("absorbing", "scalar")
                if kind not in ("scalar", "input"):
                    raise RewardFileError(f"{self.path}: unknown network.absorbing {kind!r}")
                module: torch.nn.Module = RewardNet(in_dim, hidden, float(net["clamp"]),
                                                    absorbing, kind)
            elif net["type"] == "gail_discriminator":
                module = Discriminator(self.obs_dim, int(net["hidden"]), False)
            else:
                raise RewardFileError(f"{self.path}: unknown reward network {net['type']!r}")
        self._expect(tensors, {k: tuple(v.shape) for k, v in module.state_dict().items()})
        module.load_state_dict(tensors)
        module.eval().requires_grad_(False)
        self.module = module
        if isinstance(module, RewardNet) and module.absorbing is not None:
            self.r_abs = float(module.absorbing_reward())

    @property
    def gamma(self) -> float:
        return float(self.metadata["gamma"])

    def absorbing_value(self) -> float:
        """What the learner adds to a transition that ends in a real termination, under
        ``terminations`` absorbing: gamma r_abs / (1 - gamma) (the absorbing state's value);
        0 without."""
        return 0.0 if self.r_abs is None else self.r_abs * self.gamma / (1.0 - self.gamma)

    def normalise_action(self, act: np.ndarray) -> np.ndarray:
        """a in the env's units -> the learner's normalised action in [-1, 1]."""
        return normalise_action(np.asarray(act, dtype=np.float64), self.low, self.high)

    def reward(self, obs: Any, act: Any = None) -> Any:
        """r(s, a) of a batch; the type of ``obs`` (numpy or torch) is the type returned."""
        if isinstance(obs, Tensor):
            device = obs.device
            o = obs.detach().cpu().numpy()
            a = act.detach().cpu().numpy() if isinstance(act, Tensor) else act
            return torch.from_numpy(self._reward_np(o, a)).to(device)
        return self._reward_np(np.asarray(obs), act)

    def _reward_np(self, obs: np.ndarray, act: Any) -> np.ndarray:
        if self.kind == "finite":
            s = np.asarray(obs).astype(np.int64)
            a = np.asarray(act).astype(np.int64)
            if s.shape != a.shape:
                raise ValueError(f"states {s.shape} and actions {a.shape} differ in shape")
            if s.size and (s.min() < 0 or s.max() >= self.obs_dim or a.min() < 0
                           or a.max() >= self.act_dim):
                raise ValueError(f"states must be in [0, {self.obs_dim}), actions in "
                                 f"[0, {self.act_dim})")
            return np.asarray(self.table[s, a])
        o = np.asarray(obs, dtype=np.float32)
        if o.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"observations {o.shape}: the last axis must be obs_dim {self.obs_dim}")
        lead = o.shape[:-1]
        with torch.no_grad():
            x = torch.from_numpy(o.reshape(-1, self.obs_dim))
            if self.metadata["network"]["type"] == "gail_discriminator":
                return self._gail(x).numpy().reshape(lead)
            if self.input == "sa":
                if act is None:
                    raise ValueError("this reward is r(s, a): give the actions")
                a = np.asarray(act)
                if a.shape != (*lead, self.act_dim):
                    raise ValueError(f"actions {a.shape}: expected {(*lead, self.act_dim)}")
                an = torch.from_numpy(self.normalise_action(a).astype(np.float32))
                x = torch.cat([x, an.reshape(-1, self.act_dim)], -1)
            r: Tensor = self.module(x)
        return r.numpy().reshape(lead)

    def _gail(self, x: Tensor) -> Tensor:
        net = self.metadata["network"]
        return gail_reward(self.module(x), net["output"], float(net["scale"]))

    def reward_fn(self, state: np.ndarray, action: np.ndarray, next_state: np.ndarray,
                  done: np.ndarray) -> np.ndarray:
        """imitation's ``RewardFn``: (state, action, next_state, done) -> (batch,) rewards, of
        the state before the action (``next_state`` and ``done`` unused: see
        :class:`RewardWrapper` for the absorbing value at a termination)."""
        del next_state, done
        return np.asarray(self._reward_np(np.asarray(state), action))

    __call__ = reward_fn

    def check_spaces(self, observation_space: gym.Space[Any], action_space: gym.Space[Any],
                     what: str = "env") -> None:
        """Raise :class:`RewardSpaceError` naming ``what`` and this reward where the spaces are
        not the ones the reward was learned on."""
        mine = (f"the reward {self.path} ({self.env_id}: " + (
            f"{self.obs_dim} states, {self.act_dim} actions)" if self.kind == "finite" else
            f"obs_dim {self.obs_dim}, act_dim {self.act_dim}, actions in "
            f"[{list(self.low)}, {list(self.high)}])"))
        if self.kind == "finite":
            ok = (isinstance(observation_space, gym.spaces.Discrete)
                  and isinstance(action_space, gym.spaces.Discrete)
                  and int(observation_space.n) == self.obs_dim and int(action_space.n) == self.act_dim)
        else:
            ok = (isinstance(observation_space, gym.spaces.Box)
                  and isinstance(action_space, gym.spaces.Box)
                  and int(np.prod(observation_space.shape)) == self.obs_dim
                  and int(np.prod(action_space.shape)) == self.act_dim
                  and np.allclose(np.ravel(action_space.low), self.low)
                  and np.allclose(np.ravel(action_space.high), self.high))
        if not ok:
            raise RewardSpaceError(f"{what}: observation space {observation_space} and action "
                                   f"space {action_space} do not match {mine}")


class RewardWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """A gymnasium env whose reward is the learned one: a step's reward is r(s_t, a_t) of the
    observation before the action (what the learner sums and relabels with), and the env's own
    is kept in ``info["original_reward"]``. Under ``terminations`` absorbing, a step that ends
    in a real termination also gets the absorbing state's value gamma r_abs / (1 - gamma)
    (what the learner's SAC bootstraps with there; ``absorbing=False`` leaves it out), also in
    ``info["absorbing_value"]``. The env's spaces are checked against the reward's metadata."""

    def __init__(self, env: gym.Env[Any, Any], reward: LearnedReward | str | Path,
                 absorbing: bool = True) -> None:
        super().__init__(env)
        self.learned = reward if isinstance(reward, LearnedReward) else load_reward(reward)
        spec = getattr(env, "spec", None)
        self.learned.check_spaces(env.observation_space, env.action_space,
                                  spec.id if spec is not None else type(env.unwrapped).__name__)
        self.absorbing = absorbing
        self._obs: Any = None

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset before step")
        before = self._obs
        obs, original, terminated, truncated, info = self.env.step(action)
        self._obs = obs
        lr = self.learned
        if lr.kind == "finite":
            r = float(lr.reward(np.asarray([before]), np.asarray([action]))[0])
        else:
            o = np.ravel(np.asarray(before, dtype=np.float32))[None]
            a = None if lr.input == "s" else np.ravel(np.asarray(action))[None]
            r = float(lr.reward(o, a)[0])
        info = {**info, "original_reward": original}
        if terminated and self.absorbing and lr.r_abs is not None:
            info["absorbing_value"] = lr.absorbing_value()
            r += info["absorbing_value"]
        return obs, r, terminated, truncated, info


__all__ = ["LearnedReward", "RewardFileError", "RewardSpaceError", "RewardWrapper",
           "load_reward", "read_metadata", "reward_metadata", "save_reward"]
