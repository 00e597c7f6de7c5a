"""What every client's parameter groups look like, from the settings alone.

``group -> tensor name -> (wire dtype name, shape)`` for ``env_id`` and a
:class:`~fmlirl.irl.config.LearnerConfig`, in the order a learner's ``get_groups`` returns
them: the groups a synchronisation averages (eq. 13-15: ``reward``, ``critic``, ``actor``) and
their tensors. Shapes depend on the spaces and the settings, never on the demonstrations, so
nothing here builds a learner or steps an environment: a finite MDP's sizes come from its model,
a continuous task's from its spaces (:func:`fmlirl.irl.learner.space_spec`), and the networks are
built on torch's ``meta`` device (no memory, no random draws) only to read their parameters'
names, dtypes and shapes.

The server checks every update against this spec, so no client, the first one included, can
impose other shapes on a run.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from fmlirl.irl.baselines import Discriminator
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.continuous import RewardNet
from fmlirl.irl.factory import is_finite, space_spec
from fmlirl.irl.finite import default_reward
from fmlirl.irl.mdp import make_mdp
from fmlirl.irl.sac_nets import Actor, TwinQ

__all__ = ["GroupShapes", "TensorShape", "group_shapes"]

TensorShape = tuple[str, tuple[int, ...]]
"""One tensor: its wire dtype name (``float32``, ``float64``, ...) and its shape."""
GroupShapes = dict[str, dict[str, TensorShape]]
"""group -> tensor name -> (dtype, shape), in the learner's order."""


def _named(tensors: Iterable[tuple[str, torch.Tensor]]) -> dict[str, TensorShape]:
    return {n: (str(t.dtype).removeprefix("torch."), tuple(int(d) for d in t.shape))
            for n, t in tensors}


def _finite(env_id: str, config: LearnerConfig) -> GroupShapes:
    """A finite MDP's ``reward`` = {theta: (d,)} (d features of r(s, a; theta) = phi . theta)
    and ``critic`` = {q: (S, A)}, both float64 (:class:`~fmlirl.irl.finite.FiniteLearner`)."""
    if config.irl.method != "mlirl":
        raise ValueError(f"irl.method {config.irl.method!r} needs a continuous task; {env_id} is "
                         "a finite MDP (only mlirl)")
    mdp = make_mdp(env_id)
    S, A = mdp.n_states, mdp.n_actions
    kind = default_reward(env_id) if config.finite.reward == "auto" else config.finite.reward
    d = {"tabular": S * A, "state": S}.get(kind)
    if d is None:
        d = mdp.reward_features(kind).shape[2]  # linear: the environment's own features
    return {"reward": {"theta": ("float64", (int(d),))},
            "critic": {"q": ("float64", (S, A))}}


def _continuous(env_id: str, config: LearnerConfig) -> GroupShapes:
    """The SAC learners' groups (:mod:`fmlirl.irl.continuous`, :mod:`fmlirl.irl.baselines`):
    ``reward`` the reward MLP's state dict (GAIL: its discriminator's, normalisation buffers
    included; f-IRL's discriminator stays local), ``critic`` the online twin Q's parameters,
    ``actor`` the policy's; BC has the ``actor`` only."""
    space = space_spec(env_id)
    obs_dim, act_dim = space.obs_dim, space.act_dim
    irl, hidden = config.irl, config.sac.hidden
    with torch.device("meta"):
        actor = _named(Actor(obs_dim, act_dim, hidden).named_parameters())
        if irl.method == "bc":
            return {"actor": actor}
        critic = _named(TwinQ(obs_dim + act_dim, hidden).named_parameters())
        reward_net: nn.Module
        if irl.method == "gail":
            reward_net = Discriminator(obs_dim, irl.disc_hidden, False)
        else:  # mlirl and f-IRL: the reward MLP on s or (s, a)
            in_dim = obs_dim + (act_dim if irl.reward_input == "sa" else 0)
            reward_net = RewardNet(in_dim, irl.reward_hidden, irl.reward_clamp,
                                   absorbing=irl.terminations == "absorbing",
                                   absorbing_kind=irl.absorbing_reward)
        reward = _named(reward_net.state_dict().items())
    return {"reward": reward, "critic": critic, "actor": actor}


def group_shapes(env_id: str, config: LearnerConfig) -> GroupShapes:
    """Every group of the learner that ``env_id`` and ``config`` describe (what
    :func:`fmlirl.irl.learner.make_learner` would build), as name -> (dtype, shape) per tensor,
    computed from the settings and the spaces only."""
    if is_finite(env_id):
        return _finite(env_id, config)
    return _continuous(env_id, config)
