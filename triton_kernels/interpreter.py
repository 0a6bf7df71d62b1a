"""Speed-ups of Triton's interpreter (TRITON_INTERPRET=1, how kernels run on a CPU): for the tests and the
tools that run kernels there (tools/count_launches.py). They patch the interpreter's private internals; on
a Triton version without them nothing is patched, and kernels run unchanged, only slower."""
from __future__ import annotations

import dataclasses
import os


def _interpreter_module():
    """Triton's interpreter module when kernels run in it and it has the internals the speed-ups below
    patch (they are private: another Triton version runs the suite unpatched, only slower)."""
    if os.environ.get("TRITON_INTERPRET") != "1":
        return None
    try:
        from triton.runtime import interpreter
    except ImportError:
        return None
    names = ("interpreter_builder", "_patch_lang", "_LangPatchScope", "ReduceOps")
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


def _or_reductions_in_numpy(interpreter) -> None:
    """The interpreter runs a reduction whose combine it does not know (tl.reduce_or's among them) element by
    element in Python (the edge bits' OR-reductions made the Triton executor's tests 2.7x longer): an OR's
    as numpy's bitwise_or.reduce."""
    import numpy as np
    import triton.language as tl

    if not hasattr(tl.standard, "_or_combine"):
        return
    apply_impl = interpreter.ReduceOps.apply_impl

    def apply_or_in_numpy(self, input):
        if self.combine_fn is not tl.standard._or_combine:
            return apply_impl(self, input)
        data = input[0].handle.data
        return self.to_tensor(np.bitwise_or.reduce(data, axis=self.axis, keepdims=self.keep_dims), input[0].dtype)

    interpreter.ReduceOps.apply_impl = apply_or_in_numpy


def speed_up() -> bool:
    """Patch the interpreter once, if kernels run in it and it has what the patches need: whether it is."""
    interpreter = _interpreter_module()
    if interpreter is None:
        return False
    if not getattr(interpreter, "_evconv_sped_up", False):
        _patch_language_once_per_launch(interpreter)
        _or_reductions_in_numpy(interpreter)
        # The interpreter checks every integer add, sub and mul for int32 overflow (40% of a kernel test's
        # time); compiled kernels do not, and no tensor run there comes near 2^31 elements.
        interpreter.interpreter_builder.options = dataclasses.replace(interpreter.interpreter_builder.options,
                                                                      sanitize_overflow=False)
        interpreter._evconv_sped_up = True
    return True
