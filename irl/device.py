"""Where the continuous learners compute: ``--device cpu|cuda|auto``.

One rule, so that a run draws the same numbers on every device and a CPU run is bit for bit
what it was before devices existed:

- networks, their optimisers, the SAC update's buffers and the demonstrations live on the
  *device*: torch's default device, which :func:`use_device` sets once per process (the CLI
  does it; the learning code only follows it);
- every random draw comes from a CPU ``torch.Generator`` and is moved to the device after it is
  drawn (:func:`normal`, :func:`uniform`, :func:`integers`), and the replay buffer's table stays
  on the CPU (a sampled batch is gathered there and moved, one copy per update);
- environments talk numpy: observations go in with :func:`to_device`, actions come out with
  :func:`to_numpy`. On the CPU both are no-ops (the same tensor, the same memory).

Networks are initialised on the CPU (:func:`on_cpu`) and then moved, so every device starts a
run from the same parameters.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Literal, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from fmlirl.common.config import ConfigError

DeviceName = Literal["cpu", "cuda", "auto"]
DEVICES: tuple[DeviceName, ...] = ("cpu", "cuda", "auto")
CPU = torch.device("cpu")
M = TypeVar("M", bound=nn.Module)


class DeviceUnavailableError(ConfigError):
    """``--device cuda`` where torch sees no CUDA device: a setting that cannot be used, so the
    commands' ConfigError handling reports it in one line."""


def resolve_device(name: str) -> torch.device:
    """The device ``name`` (cpu, cuda, auto: cuda if torch sees one, else cpu) means here; a
    :class:`DeviceUnavailableError` naming the cause for cuda where there is none."""
    if name not in DEVICES:
        raise ValueError(f"--device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "cpu":
        return CPU
    if torch.cuda.is_available():
        return torch.device("cuda")
    if name == "auto":
        return CPU
    why = ("this torch is a CPU-only build" if torch.version.cuda is None
           else "torch sees no CUDA device (check the driver and CUDA_VISIBLE_DEVICES)")
    raise DeviceUnavailableError(f"--device cuda: {why} ({torch.__version__}); use --device cpu or auto")


def use_device(name: str) -> torch.device:
    """Make ``name``'s device the process's default device for the learners built from now on;
    cpu changes nothing. Returns the device."""
    device = resolve_device(name)
    if device != current_device():
        torch.set_default_device(device)
    return device


def current_device() -> torch.device:
    """The device the learners compute on (torch's default device)."""
    return torch.get_default_device()


def to_device(t: Tensor) -> Tensor:
    """``t`` on the learners' device (itself on the CPU)."""
    return t.to(current_device())


def cpu_clone(t: Tensor) -> Tensor:
    """A detached copy of ``t`` on the CPU, made in one copy on any device: what leaves a
    learner (its groups)."""
    return t.detach().to(CPU, copy=True)


def to_numpy(t: Tensor) -> np.ndarray:
    """``t``'s values as a numpy array (sharing memory on the CPU)."""
    out: np.ndarray = t.detach().cpu().numpy()
    return out


@contextlib.contextmanager
def on_cpu() -> Iterator[None]:
    """Build tensors and modules on the CPU inside, whatever the default device."""
    with torch.device(CPU):
        yield


def moved(module: M) -> M:
    """``module`` (built under :func:`on_cpu`) on the learners' device; the same object."""
    return module.to(current_device())


def normal(shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
    """Standard normal draws of ``shape`` from the CPU ``generator``, on the device."""
    return to_device(torch.randn(shape, generator=generator, device=CPU))


def uniform(shape: tuple[int, ...], generator: torch.Generator,
            dtype: torch.dtype = torch.float32) -> Tensor:
    """Uniform [0, 1) draws of ``shape`` from the CPU ``generator``, on the device."""
    return to_device(torch.rand(shape, generator=generator, dtype=dtype, device=CPU))


def integers(high: int, shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
    """Uniform integers in [0, high) of ``shape`` from the CPU ``generator``, on the device."""
    return to_device(torch.randint(high, shape, generator=generator, device=CPU))
