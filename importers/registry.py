"""Handlers from ONNX nodes to IR nodes, one per (op type, since-version).

A handler registered at since-version v serves every opset whose schema for
that op has since_version >= v, up to the next registered version. Lookup
normalises the model's opset through onnx.defs, as onnx2torch does.
"""
from __future__ import annotations

import onnx

HANDLERS: dict[str, dict[int, object]] = {}
MAX_OPSET = 28  # (every handled op's schema read up to here: since 22 only new types, but SpaceToDepth's mode)


def handler(*op_types: str, since: int = 1):
    def register(fn):
        for op_type in op_types:
            versions = HANDLERS.setdefault(op_type, {})
            if since in versions:
                raise RuntimeError(f"handler for {op_type} since {since} registered twice")
            versions[since] = fn
        return fn

    return register


def schema_version(op_type: str, opset: int, domain: str = "") -> int | None:
    try:
        return onnx.defs.get_schema(op_type, opset, domain).since_version
    except onnx.defs.SchemaError:
        return None


def lookup(op_type: str, domain: str, opset: int):
    if domain not in ("", "ai.onnx") or op_type not in HANDLERS:
        return None
    since = schema_version(op_type, opset)
    if since is None:
        return None
    usable = [v for v in HANDLERS[op_type] if v <= since]
    return HANDLERS[op_type][max(usable)] if usable else None


def supported_ops() -> list[str]:
    return sorted(HANDLERS)
