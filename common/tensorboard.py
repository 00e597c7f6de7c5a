"""TensorBoard event files of a run's rows (``fml simulate --tensorboard DIR``, ``fml-server
--tensorboard-dir DIR``): the optional ``tensorboard`` extra (``pip install 'fmlirl[tensorboard]'``).

One scalar per number of a round's row (the row of metrics.jsonl), at step = the round, tagged
by prefix as stable-baselines3 writes its logs (``eval/``, ``train/``-like sections, ``time/``):

- keys that already have a section keep it (``irl/reward_gap_mean``, ``sac/critic_loss_mean``,
  ``fed/grad_L_norm``);
- ``true_return_mean`` -> ``eval/true_return_mean``; ``wall_seconds``, ``round_seconds``,
  ``local_steps_done`` -> ``time/...``; ``updates`` -> ``federation/updates``;
- per-group maps (``bytes_in``, ``wire_ratio_in``, ...) -> ``comm/<key>/<group>``;
- each client's evaluation -> ``clients/<index>/true_return``.

Lists other than the clients' (``selected``, ``missing``) and text are not scalars and are left
out; so is anything non-finite.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fmlirl.common.config import ConfigError

_TIME = ("wall_seconds", "round_seconds", "local_steps_done")


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def scalars(row: Mapping[str, Any]) -> dict[str, float]:
    """The scalars of one row, by tag (see the module docstring)."""
    out: dict[str, float] = {}
    for key, value in row.items():
        if key == "round":
            continue
        if key == "clients" and isinstance(value, list):
            for c in value:
                r = _number(c.get("eval/true_return")) if isinstance(c, Mapping) else None
                if r is not None:
                    out[f"clients/{c['client']}/true_return"] = r
            continue
        if isinstance(value, Mapping):
            for g, v in value.items():
                n = _number(v)
                if n is not None:
                    out[f"comm/{key}/{g}"] = n
            continue
        n = _number(value)
        if n is None:
            continue
        if "/" in key:
            tag = key
        elif key == "true_return_mean":
            tag = "eval/true_return_mean"
        elif key in _TIME:
            tag = f"time/{key}"
        else:
            tag = f"federation/{key}"
        out[tag] = n
    return out


class TensorBoardSink:
    """Writes each row it is called with as scalars into an event file under ``logdir``."""

    def __init__(self, logdir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter  # optional extra: tensorboard
        except ImportError as e:
            raise ConfigError(f"TensorBoard logging needs the tensorboard package ({e}); install "
                              "the extra: pip install 'fmlirl[tensorboard]'") from None
        Path(logdir).mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(log_dir=str(logdir))

    def __call__(self, row: Mapping[str, Any]) -> None:
        step = int(row["round"])
        for tag, value in scalars(row).items():
            self.writer.add_scalar(tag, value, step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
