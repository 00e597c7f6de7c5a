"""Tensor maps on disk: safetensors, never pickle."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from fmlirl.common.files import replaced_atomically


def save_tensors(path: str | Path, tensors: Mapping[str, torch.Tensor],
                 metadata: Mapping[str, str] | None = None) -> None:
    """Write ``tensors`` atomically (:func:`fmlirl.common.files.replaced_atomically`)."""
    with replaced_atomically(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp),
                  metadata=dict(metadata) if metadata else None)


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))
