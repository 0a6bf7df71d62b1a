"""One suite over every executor: tests of incremental semantics take the `executor` fixture."""
from __future__ import annotations

import pytest

from .helpers import INCREMENTAL_EXECUTORS


@pytest.fixture(params=INCREMENTAL_EXECUTORS)
def executor(request) -> str:
    return request.param
