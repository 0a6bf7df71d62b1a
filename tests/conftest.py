"""One suite over every executor: tests of incremental semantics take the `executor` fixture. Without a
GPU, Triton kernels run in Triton's interpreter (set before anything imports triton)."""
from __future__ import annotations

import os

import pytest

from .helpers import INCREMENTAL_EXECUTORS, cuda_available

if not cuda_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")


@pytest.fixture(params=INCREMENTAL_EXECUTORS)
def executor(request) -> str:
    return request.param
