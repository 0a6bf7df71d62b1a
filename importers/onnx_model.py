"""ModelProto -> IR: read and check a model, then bind concrete input shapes.

`load_model` reads the file and checks what can be checked without shapes:
every value defined, no cycle, every op supported. `OnnxModel.bind` fixes the
input shapes, runs onnx's shape inference, converts each node through its
registered handler and folds every node whose inputs are all constant with
the NumPy interpreter (so Shape -> Gather -> Concat -> Reshape chains vanish).
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from google.protobuf.message import DecodeError
from onnx import numpy_helper

from ..errors import (ModelLoadError, ShapeError, ShapeInferenceError, SymbolicDimsError, UndefinedValueError,
                      UnsupportedOpError)
from ..ir import Graph, Node, Value, named_state_pairs, toposort
from ..passes import fold_batchnorm, fold_constant, fuse_boolean_regions, fuse_quantize_pairs, fuse_swish, probe_shapes

from . import ops  # noqa: F401  (registers the handlers)
from .context import Alias, ImportContext
from .registry import MAX_OPSET, lookup, supported_ops


@dataclass
class InputSpec:
    name: str
    shape: tuple  # ints, or str for a symbolic dim, or None for an unnamed unknown dim
    dtype: np.dtype

    @property
    def symbolic(self) -> list:
        return [d for d in self.shape if not isinstance(d, int)]


def _elem_dtype(type_proto) -> np.dtype:
    return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(type_proto.tensor_type.elem_type))


def _dims(type_proto) -> tuple | None:
    if not type_proto.tensor_type.HasField("shape"):
        return None
    return tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or None)
                 for d in type_proto.tensor_type.shape.dim)


class OnnxModel:
    """A checked ONNX model, not yet bound to input shapes."""

    def __init__(self, proto: onnx.ModelProto, source: str = "<model>"):
        self.proto, self.source = proto, source
        self.opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), 1)
        initializers = {init.name for init in proto.graph.initializer}
        self.inputs = [InputSpec(i.name, _dims(i.type) or (), _elem_dtype(i.type))
                       for i in proto.graph.input if i.name not in initializers]
        self.outputs = [o.name for o in proto.graph.output]
        self.batch_defaults: dict[str, str] = {}  # input -> its symbolic batch dim, bound to 1 by default
        self.state_sizes: dict[str, tuple] = {}  # state input -> (the output whose inferred shape it took, the shape)
        self.float16_inputs: set[str] = set()  # a float16 model's inputs (load_model widens it): float16 feeds too
        self.batch: int | None = None  # set by rebatched: every output must keep it

    def unsupported(self) -> list[dict]:
        """Nodes without a handler: name, op, domain, opset."""
        return [dict(node=n.name, op=n.op_type, domain=n.domain or "ai.onnx", opset=self.opset)
                for n in self.proto.graph.node if lookup(n.op_type, n.domain, self.opset) is None]

    def input_shapes(self, given: dict | None = None, states: dict | None = None) -> dict[str, tuple[int, ...]]:
        """Concrete shape per input: the model's where static, else `given`. A symbolic dim given for one
        input binds the same symbol in every other input (voxel 1x5xHxW binds the state's H and W); a
        symbolic leading dim not given is the batch, bound to 1 (recorded in `batch_defaults`). A recurrent
        state input whose dims stay symbolic (named apart from the event input's, or at a lower resolution)
        takes the shape onnx's shape inference gives the output fed back to it (`states`: {input: output}
        beside the pairs the names show; recorded in `state_sizes`)."""
        given = dict(given or {})
        unknown = set(given) - {i.name for i in self.inputs}
        if unknown:
            raise ShapeError(f"shape given for unknown input(s) {sorted(unknown)}; inputs: {[i.name for i in self.inputs]}")
        for name, shape in given.items():
            if not all(isinstance(d, (int, np.integer)) and d > 0 for d in shape):
                raise ShapeError(f"input '{name}': every dim must be a whole number >= 1, got {_fmt(shape)}")
        symbols = {d: g for spec in self.inputs if spec.name in given
                   for d, g in zip(spec.shape, given[spec.name]) if isinstance(d, str)}
        shapes = {}
        for spec in self.inputs:
            shape = tuple(given.get(spec.name, [symbols.get(d, d) for d in spec.shape]))
            if shape and not isinstance(shape[0], int):  # a symbolic leading (batch) dim nobody gave: 1
                self.batch_defaults[spec.name] = spec.shape[0] or "?"
                shape = (1,) + shape[1:]
            if len(shape) != len(spec.shape) or any(isinstance(s, int) and s != g for s, g in zip(spec.shape, shape)):
                raise ShapeError(f"input '{spec.name}' expects shape {_fmt(spec.shape)}, got {_fmt(shape)}")
            shapes[spec.name] = shape
        symbolic = [spec for spec in self.inputs if not all(isinstance(d, int) and d > 0 for d in shapes[spec.name])]
        if symbolic:
            shapes.update(self._state_shapes(shapes, symbolic, states or {}))
        return shapes

    def _state_shapes(self, shapes: dict, symbolic: list[InputSpec], states: dict) -> dict:
        """The shapes of the symbolic inputs that are recurrent states, from their outputs' inferred shapes
        with the other inputs bound; any other symbolic input (or one whose output stays symbolic too) is
        refused by name."""
        named = named_state_pairs([i.name for i in self.inputs], self.outputs)
        fed_from = {spec.name: states.get(spec.name) or (named[spec.name] + [None])[0] for spec in symbolic}
        unpaired = next((spec for spec in symbolic if fed_from[spec.name] is None), None)
        if unpaired:
            raise SymbolicDimsError(unpaired.name, unpaired.shape)
        proto = copy.deepcopy(self.proto)
        for value in proto.graph.input:
            if value.name in shapes and value.name not in fed_from:
                _set_dims(value, shapes[value.name])
        del proto.graph.value_info[:]
        for out in proto.graph.output:
            out.type.tensor_type.ClearField("shape")
        try:
            inferred = onnx.shape_inference.infer_shapes(proto, data_prop=True).graph.output
        except (onnx.shape_inference.InferenceError, onnx.checker.ValidationError):
            inferred = []
        outputs = {o.name: _dims(o.type) for o in inferred}
        sized = {}
        for spec in symbolic:
            shape = outputs.get(fed_from[spec.name]) or ()
            if (len(shape) != len(spec.shape) or not all(isinstance(d, int) and d > 0 for d in shape)
                    or any(isinstance(s, int) and s != d for s, d in zip(spec.shape, shape))):
                raise SymbolicDimsError(spec.name, spec.shape)
            sized[spec.name] = shape
            self.state_sizes[spec.name] = fed_from[spec.name], shape
        return sized

    def rebatched(self, batch: int) -> "OnnxModel":
        """The same model taking `batch` streams at once (one per batch row): the leading dim of every input
        of rank >= 2, 1 or symbolic in the file, becomes `batch`. A graph that fixes the batch inside (a
        Reshape to [1, -1]) is refused at `bind`, naming the output that lost the batch and its node."""
        if batch < 1:
            raise ShapeError(f"batch {batch}: a number of streams, >= 1")
        proto = copy.deepcopy(self.proto)
        for value in proto.graph.input:
            dims = value.type.tensor_type.shape.dim
            if value.name not in {i.name for i in self.inputs} or len(dims) < 2:
                continue
            if dims[0].HasField("dim_value") and dims[0].dim_value not in (1, batch):
                raise ShapeError(f"input '{value.name}' fixes its batch to {dims[0].dim_value}; only a batch of 1, "
                                 f"of {batch} or a symbolic one can become {batch}")
            dims[0].Clear()
            dims[0].dim_value = batch
        model = OnnxModel(proto, f"{self.source} (batch {batch})")
        model.batch, model.float16_inputs = batch, self.float16_inputs
        return model

    def bind(self, shapes: dict | None = None) -> Graph:
        shapes = self.input_shapes(shapes)
        proto = copy.deepcopy(self.proto)
        graph = proto.graph
        for inp in graph.input:
            if inp.name in shapes:
                _set_dims(inp, shapes[inp.name])
        del graph.value_info[:]  # stale symbolic annotations would shadow the concrete ones
        for out in graph.output:
            out.type.tensor_type.ClearField("shape")
        try:
            inferred = onnx.shape_inference.infer_shapes(proto, strict_mode=True, data_prop=True)
        except (onnx.shape_inference.InferenceError, onnx.checker.ValidationError) as exc:
            raise ShapeInferenceError(f"onnx shape inference failed with inputs {shapes}: {_first_line(exc)}") from None
        types = {vi.name: (_dims(vi.type), _elem_dtype(vi.type)) for vi in
                 list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)
                 if vi.type.HasField("tensor_type")}
        check_memory(types.values(), shapes, "the model's activations alone")
        constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
        ir = _convert(self, graph, types, constants, shapes)
        if self.batch is not None:
            _check_batch_kept(ir, self.batch)
        return ir


def _check_batch_kept(ir: Graph, batch: int) -> None:
    """A graph that fixes its batch inside mixes the streams' rows: refuse it rather than answer wrongly."""
    for name in ir.outputs:
        shape = ir.values[name].shape
        if len(shape) and shape[0] != batch:
            producer = next(n for n in ir.nodes if name in n.outputs)
            raise ShapeError(f"output '{name}' has leading dim {shape[0]}, not the batch {batch}: the graph fixes its "
                             f"batch inside (e.g. a Reshape to [1, ...] before node '{producer.name}'); re-export it "
                             "with a dynamic batch dim")


def check_memory(arrays, shapes: dict, what: str) -> None:
    """Refuse input shapes whose arrays ((dims, dtype) pairs: every activation once, a lower bound of what
    a run holds) exceed this machine's memory, before anything is allocated."""
    need = sum(int(np.prod(dims)) * np.dtype(dtype).itemsize for dims, dtype in arrays
               if dims is not None and all(isinstance(d, int) for d in dims))
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # no sysconf (Windows): nothing to compare with
        return
    if need > have:
        given = ", ".join(f"{name}={'x'.join(map(str, shape))}" for name, shape in shapes.items())
        raise ShapeError(f"inputs {given}: {what} need {need / 2**30:.1f} GiB, more than "
                         f"this machine's {have / 2**30:.1f} GiB of memory; give smaller shapes")


def _convert(model: OnnxModel, graph, types, constants, shapes) -> Graph:
    ctx = ImportContext(model.opset, types, constants)
    aliases: dict[str, str] = {}
    nodes: list[Node] = []
    for index, proto_node in enumerate(graph.node):
        proto_node.name = proto_node.name or f"{proto_node.op_type}_{index}"
        for i, name in enumerate(proto_node.input):
            proto_node.input[i] = aliases.get(name, name)
        handler = lookup(proto_node.op_type, proto_node.domain, model.opset)
        ctx.node = proto_node
        result = handler(proto_node, ctx)
        for item in result if isinstance(result, list) else [result]:
            if isinstance(item, Alias):
                aliases[proto_node.output[0]] = item.source
            elif isinstance(item, dict):
                constants.update(item)
            elif not fold_constant(item, constants):
                _learn_missing_shapes(item, ctx)
                nodes.append(item)
    outputs, renamed = [], {}
    for name in model.outputs:
        source = aliases.get(name)
        if source is None:
            outputs.append(name)
            continue
        source = renamed.get(source, source)
        producer = next((n for n in nodes if source in n.outputs), None)
        if producer is not None and source not in model.outputs:
            _rename(nodes, source, name)  # the value takes the graph output's name
            renamed[source] = name
        else:
            nodes.append(Node("Identity", f"{name}__identity", [source], [name]))
        outputs.append(name)
    used = {name for node in nodes for name in node.inputs} | set(outputs)
    constants = {k: v for k, v in constants.items() if k in used}
    values = {}
    for name in list(shapes) + [out for node in nodes for out in node.outputs]:
        shape, dtype = shapes.get(name), types.get(name, (None, np.dtype(np.float32)))[1]
        values[name] = Value(name, shape if shape is not None else ctx.shape(name), dtype)
    for name, array in constants.items():
        values[name] = Value(name, array.shape, array.dtype)
    ir = Graph(nodes, values, constants, list(shapes), outputs, model.opset, graph.name or "graph")
    fold_batchnorm(ir)
    fuse_swish(ir)
    fuse_boolean_regions(ir)
    fuse_quantize_pairs(ir)
    ir.verify()
    return ir


def _learn_missing_shapes(node: Node, ctx: ImportContext) -> None:
    """Where onnx's inference left an output shape unknown, run the node once on zeros to learn it."""
    shapes = [ctx.types.get(out, (None,))[0] for out in node.outputs]
    if all(shape is not None and all(isinstance(d, int) for d in shape) for shape in shapes):
        return
    args = [ctx.constants[n] if n in ctx.constants else np.zeros(ctx.shape(n), ctx.dtype(n)) if n else None
            for n in node.inputs]
    ctx.types.update(zip(node.outputs, probe_shapes(node, args)))


def _rename(nodes, old, new):
    for node in nodes:
        node.inputs = [new if n == old else n for n in node.inputs]
        node.outputs = [new if n == old else n for n in node.outputs]


def _set_dims(value_info, shape):
    dims = value_info.type.tensor_type.shape.dim
    del dims[:]
    for d in shape:
        dims.add().dim_value = d


def _fmt(shape) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


def _first_line(exc) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def load_model(source, strict: bool = True, name: str | None = None) -> OnnxModel:
    """Read and check an ONNX model (a path, bytes or a ModelProto); `name` labels it in messages.

    strict: raise UnsupportedOpError on the first unsupported node; else the
    caller asks `unsupported()`.
    """
    if isinstance(source, onnx.ModelProto):
        proto, name = source, name or "<ModelProto>"
    else:
        name = name or ("<bytes>" if isinstance(source, bytes) else str(source))
        proto = _read(source, name)
    _check_structure(proto, name)
    widened = _float32_of(proto)
    model = OnnxModel(widened or proto, name)
    model.float16_inputs = {i.name for i in proto.graph.input if widened and _elem_dtype(i.type) == np.float16}
    if model.opset > MAX_OPSET:
        raise ModelLoadError(f"{name}: opset {model.opset} is newer than the newest supported ({MAX_OPSET})")
    if model.opset > onnx.defs.onnx_opset_version():
        raise ModelLoadError(f"{name}: opset {model.opset} is newer than the installed onnx {onnx.__version__} knows "
                             f"({onnx.defs.onnx_opset_version()}): upgrade onnx")
    if strict:
        for node in proto.graph.node:
            if lookup(node.op_type, node.domain, model.opset) is None:
                raise UnsupportedOpError(node.name, node.op_type, node.domain, model.opset, supported_ops())
    checked = proto
    if any(not out.type.tensor_type.HasField("shape") for out in proto.graph.output):
        # onnx's checker wants shapes on graph outputs (onnxruntime does not): check with inferred ones, and
        # where onnx infers none (a function op's, e.g. GroupNormalization) an empty one, in the checked copy
        # only: binding infers (or runs) every shape itself
        checked = onnx.shape_inference.infer_shapes(proto)
        for out in checked.graph.output:
            if out.type.HasField("tensor_type") and not out.type.tensor_type.HasField("shape"):
                out.type.tensor_type.shape.SetInParent()
    try:
        onnx.checker.check_model(checked)
    except onnx.checker.ValidationError as exc:
        raise ModelLoadError(f"{name}: onnx's checker rejects the model: {_first_line(exc)}") from None
    return model


def _float32_of(proto: onnx.ModelProto) -> onnx.ModelProto | None:
    """A float16 model (or one with float16 parts) as float32: its float16 initializers, constants and
    declared values widened and its casts to float16 made casts to float32, so that evconv's increments stay
    exact and its kernels (float32) run it; onnxruntime's reference runs the same widened model. None where
    nothing is float16."""
    half = onnx.TensorProto.FLOAT16

    def parts(graph):  # (declared types, initializers, tensor attributes, cast attributes) that are float16
        declared = [v.type.tensor_type for v in list(graph.input) + list(graph.output) + list(graph.value_info)
                    if v.type.HasField("tensor_type") and v.type.tensor_type.elem_type == half]
        attrs = [attr for node in graph.node for attr in node.attribute]
        return (declared, [init for init in graph.initializer if init.data_type == half],
                [attr.t for attr in attrs if attr.type == onnx.AttributeProto.TENSOR and attr.t.data_type == half],
                [attr for attr in attrs if attr.name in ("to", "dtype") and attr.type == onnx.AttributeProto.INT
                 and attr.i == half])

    if not any(parts(proto.graph)):
        return None
    widened = copy.deepcopy(proto)
    declared, initializers, tensors, casts = parts(widened.graph)
    for tensor_type in declared:
        tensor_type.elem_type = onnx.TensorProto.FLOAT
    for tensor in initializers + tensors:
        tensor.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(tensor).astype(np.float32), tensor.name))
    for attr in casts:
        attr.i = onnx.TensorProto.FLOAT
    return widened


def _read(source, name) -> onnx.ModelProto:
    if not isinstance(source, bytes):
        path = Path(source)
        if path.is_dir():
            models = sorted(p.name for p in path.glob("*.onnx"))
            raise ModelLoadError(f"{name}: is a folder, not an .onnx file"
                                 + (f"; it holds {', '.join(models[:5])}" if models else ""))
        if not path.is_file():
            raise ModelLoadError(f"{name}: no such file")
    try:
        proto = onnx.load_model_from_string(source) if isinstance(source, bytes) else onnx.load(str(source))
    except onnx.checker.ValidationError as exc:  # (where an initializer's external data file is not)
        raise ModelLoadError(f"{name}: its weights are stored outside it and cannot be read: {_first_line(exc)}; "
                             "keep the data file(s) beside the .onnx file, as exported") from None
    except (DecodeError, RuntimeError, ValueError, OSError) as exc:
        raise ModelLoadError(f"{name}: not a readable ONNX model (truncated or another format): {_first_line(exc)}") from None
    if not proto.HasField("graph") or not proto.graph.node:
        raise ModelLoadError(f"{name}: not an ONNX model, or truncated: it has no graph nodes")
    return proto


def _check_structure(proto: onnx.ModelProto, name: str) -> None:
    """Every read defined somewhere; nodes orderable (sorted in place if they were not)."""
    graph = proto.graph
    available = {i.name for i in graph.input} | {i.name for i in graph.initializer}
    produced = {out for node in graph.node for out in node.output}
    for index, node in enumerate(graph.node):
        for inp in node.input:
            if inp and inp not in available and inp not in produced:
                label = node.name or f"{node.op_type}_{index}"
                raise UndefinedValueError(f"{name}: node '{label}' ({node.op_type}) reads '{inp}', which is not "
                                          "defined: no initializer, graph input or node output has that name")
    shells = [Node(n.op_type, n.name or f"{n.op_type}_{i}", list(n.input), list(n.output), {"index": i})
              for i, n in enumerate(graph.node)]
    order = [s.attrs["index"] for s in toposort(shells, available)]
    if order != list(range(len(order))):
        sorted_nodes = [copy.deepcopy(graph.node[i]) for i in order]
        del graph.node[:]
        graph.node.extend(sorted_nodes)
