"""One suite over every executor: tests of incremental semantics take the `executor` fixture. Without a
GPU, Triton kernels run in Triton's interpreter: set before anything imports triton (helpers does)."""
from __future__ import annotations

import dataclasses
import os

import pytest

try:
    import torch

    if not torch.cuda.is_available():
        os.environ.setdefault("TRITON_INTERPRET", "1")
except ImportError:
    pass

from .helpers import INCREMENTAL_EXECUTORS  # noqa: E402


def _interpreter_module():
    """Triton's interpreter module when kernels run in it and it has the internals the speed-ups below
    patch (they are private: another Triton version runs the suite unpatched, only slower)."""
    if os.environ.get("TRITON_INTERPRET") != "1":
        return None
    try:
        from triton.runtime import interpreter
    except ImportError:
        return None
    names = ("interpreter_builder", "_patch_lang", "_LangPatchScope")
    if not all(hasattr(interpreter, name) for name in names) or \
            not dataclasses.is_dataclass(interpreter.interpreter_builder.options) or \
            not hasattr(interpreter.interpreter_builder.options, "sanitize_overflow"):
        return None
    return interpreter


def _patch_language_once_per_launch(interpreter) -> None:
    """The interpreter re-patches triton.language (an inspect.getmembers of four modules) on every call of
    a @triton.jit helper, although the launch around it has patched it already: a third of an executor
    test's time. Inside a launch, a helper that sees only language modules patched already gets an empty
    patch scope (one that sees another, as Triton's own helpers see triton.language.core, is patched)."""
    import triton.language as tl

    patch_lang, patched = interpreter._patch_lang, set()

    def patch_lang_once(fn):
        languages = {id(value) for value in fn.__globals__.values() if value is tl or value is tl.core}
        if patched and languages <= patched:
            return interpreter._LangPatchScope()
        launch = not patched
        scope = patch_lang(fn)
        patched.update(languages)
        if launch:  # the launch's scope: its restore ends the launch
            restore = scope.restore

            def restore_and_end_the_launch():
                patched.clear()
                restore()

            scope.restore = restore_and_end_the_launch
        return scope

    interpreter._patch_lang = patch_lang_once


INTERPRETER = _interpreter_module()
if INTERPRETER is not None:
    _patch_language_once_per_launch(INTERPRETER)
    # The interpreter checks every integer add, sub and mul for int32 overflow (40% of a test's time);
    # compiled kernels do not, and no test's tensors come near 2^31 elements.
    INTERPRETER.interpreter_builder.options = dataclasses.replace(INTERPRETER.interpreter_builder.options,
                                                                  sanitize_overflow=False)


@pytest.fixture(params=INCREMENTAL_EXECUTORS)
def executor(request) -> str:
    return request.param
