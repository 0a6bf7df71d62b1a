"""The op registries agree: importer handlers, the IR's op groups, the dense interpreter, the increment rules."""
from __future__ import annotations

import subprocess
import sys

import pytest

import evconv as ev
from evconv.errors import IncrementalOpError
from evconv.executors import numpy_ref
from evconv.importers.registry import HANDLERS
from evconv.ir import OP_GROUPS, OpGroup
from evconv.rules import GROUP_KINDS, Kind, rule_for

from .test_ops import BOOLEAN, CASES, CHAINS, case_model

FOLDED_ONLY = {"Constant", "Shape", "ConstantOfShape"}  # always constant: folded away (test_shape_chain_folds_into_reshape)
INSERTED_BY_PASSES = {"Sparsify"}
FOLDED_IN_CHAINS = {"Range"}  # (test_shape_arithmetic_folds)


def _imported(model):
    return ev.load_model(model).bind()


def test_every_handler_has_a_case_and_every_ir_op_is_emitted_interpreted_and_ruled():
    chains = [*CHAINS.values(), *BOOLEAN.values()]
    graphs = [_imported(case_model(name)) for name in CASES] + [_imported(build()) for build in chains]
    onnx_ops = {CASES[name][0] for name in CASES} | {n.op_type for build in chains for n in build().graph.node}
    assert set(HANDLERS) == onnx_ops | FOLDED_ONLY
    emitted = {node.op for graph in graphs for node in graph.nodes}
    emitted |= {sub.op for graph in graphs for node in graph.nodes if node.op == "Elementwise" for sub in node.attrs["nodes"]}
    assert emitted | INSERTED_BY_PASSES | FOLDED_IN_CHAINS == set(OP_GROUPS) == set(numpy_ref.OPS)
    assert set(GROUP_KINDS) == set(OpGroup)
    for graph in graphs:
        for node in graph.nodes:
            if graph.values[node.outputs[0]].dtype == bool:
                with pytest.raises(IncrementalOpError, match=f"node '{node.name}' \\({node.op}\\) computes the boolean"):
                    rule_for(graph, node)
            else:
                rule_for(graph, node)  # every other emitted node has a rule


def test_rule_kinds_follow_which_inputs_are_constant():
    def kind(name):
        graph = _imported(case_model(name))
        return rule_for(graph, graph.nodes[0]).kind

    assert kind("mul") is Kind.PRODUCT and kind("gemm_two_variables") is Kind.PRODUCT
    assert kind("matmul_const_right") is Kind.LINEAR and kind("div_const") is Kind.LINEAR
    assert kind("relu") is Kind.ACCUMULATOR and kind("maxpool") is Kind.ACCUMULATOR
    assert kind("softmax") is Kind.DENSE and kind("gather_const_indices") is Kind.LINEAR
    assert kind("grid_sample_constant_grid") is Kind.LINEAR and kind("grid_sample") is Kind.DENSE
    assert kind("einsum_channel_mix") is Kind.LINEAR and kind("einsum_batched_product") is Kind.PRODUCT
    assert kind("einsum_implicit_three") is Kind.DENSE and kind("cumsum") is Kind.LINEAR
    assert kind("scatter_elements_add_negative") is Kind.LINEAR and kind("scatter_nd_mul_opset16") is Kind.DENSE
    assert kind("scatter_elements_min_opset18") is Kind.DENSE


def _fresh_python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_imports_go_one_way():
    """The importer loads alone (no cycle through the session), and the IR loads without onnx."""
    assert _fresh_python("import evconv.importers; print(evconv.importers.load_model.__module__)").strip() == \
        "evconv.importers.onnx_model"
    assert _fresh_python("import sys, evconv.ir, evconv.rules, evconv.tiles; print('onnx' in sys.modules)").strip() == "False"
    assert _fresh_python("import importlib.util as u; print([n for n in ('runtime', 'tools', 'importers') "
                         "if u.find_spec(n)])").strip() == "[]"
