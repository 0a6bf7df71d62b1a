"""Executors by name: dense ones run a bound graph on full tensors, incremental ones advance the planned
state of a stream by increments (runtime.executors.base says what each implements). The NumPy ones are
the specification; a new executor is one module with a class, named here."""
from __future__ import annotations

import os
import sys
from importlib import import_module

from ..errors import EvconvError

# name -> (module, class): loaded on first use, so the NumPy path never imports torch
DENSE = {"numpy": ("numpy_ref", "NumpyDenseExecutor"), "torch": ("torch_ref", "TorchDenseExecutor")}
INCREMENTAL = {"numpy": ("numpy_incremental", "NumpyIncrementalExecutor"),
               "triton": ("triton_incremental", "TritonIncrementalExecutor")}
DEFAULTS = {"dense": {"cpu": "numpy", "cuda": "torch"}, "incremental": {"cpu": "numpy", "cuda": "triton"}}


def _load(table: dict, kind: str, name: str | None, device: str):
    if name is None:
        if device not in DEFAULTS[kind]:
            raise EvconvError(f"device '{device}': no {kind} executor runs there; devices: {sorted(DEFAULTS[kind])}")
        name = DEFAULTS[kind][device]
    if name not in table:
        raise EvconvError(f"no {kind} executor named '{name}'; executors: {sorted(table)}")
    module, cls = table[name]
    return getattr(import_module(f".{module}", __name__), cls)


def dense_executor(name: str | None = None, device: str = "cpu"):
    """An instance of the dense executor `name`, or the default one on `device`."""
    return _load(DENSE, "dense", name, device)(device=device)


def incremental_executor_class(name: str | None = None, device: str = "cpu"):
    return _load(INCREMENTAL, "incremental", name, device)


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when torch sees a CUDA GPU, else "cpu"; "cuda" must exist."""
    if device not in ("auto", "cpu", "cuda"):
        raise EvconvError(f"device '{device}': devices are auto, cpu and cuda")
    if device == "cpu" or (device == "auto" and not _gpu_driver_present()):
        return "cpu"  # (without importing torch: seconds on a CPU machine)
    try:
        import torch
    except ImportError:
        available = False
    else:
        available = torch.cuda.is_available()
    if device == "cuda" and not available:
        raise EvconvError("device 'cuda': no CUDA GPU is visible to torch (or torch is not installed)")
    return "cuda" if available else "cpu"


def _gpu_driver_present() -> bool:
    """False only where no GPU can be: a Linux without NVIDIA's (or WSL's) device files."""
    return not sys.platform.startswith("linux") or any(os.path.exists(p) for p in ("/dev/nvidiactl", "/dev/dxg"))
