"""Shared fixtures: single-threaded torch, the bundled shards."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"


@pytest.fixture(autouse=True, scope="session")
def _single_thread() -> None:
    torch.set_num_threads(1)


def bundled(env_id: str) -> list[Path]:
    from fmlirl.common.shards import bundled_shards

    paths = bundled_shards(env_id)
    assert paths, f"no bundled shards for {env_id}"
    return paths
