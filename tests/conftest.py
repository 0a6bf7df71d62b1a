"""One suite over every executor: tests of incremental semantics take the `executor` fixture. Without a
GPU, Triton kernels run in Triton's interpreter: set before anything imports triton (helpers does)."""
from __future__ import annotations

import os

import pytest

try:
    import torch

    if not torch.cuda.is_available():
        os.environ.setdefault("TRITON_INTERPRET", "1")
except ImportError:
    pass

from evconv.triton_kernels import interpreter  # noqa: E402

from .helpers import INCREMENTAL_EXECUTORS  # noqa: E402

interpreter.speed_up()  # (where kernels run in Triton's interpreter)


@pytest.fixture(params=INCREMENTAL_EXECUTORS)
def executor(request) -> str:
    return request.param
