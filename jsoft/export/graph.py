"""A traced JAX function as one ONNX graph: the jaxpr's equations become ONNX nodes, one primitive at a time.

`to_graph(fn, inputs, in_names, out_names)` traces fn with `jax.make_jaxpr` (the weights closed over
become the jaxpr's constants), inlines nested `jit` calls, folds every equation whose inputs are all
constants at export time (weight reshapes, iota, eye: they become initializers, so the graph holds only
what depends on the inputs) and writes each remaining primitive as ONNX operators of `OPSET`.
Written with the `onnx` helper API directly rather than through jax2onnx, which pulls in flax, orbax,
tensorstore and the Hugging Face hub (docs/export.md). Primitives it does not know raise
NotImplementedError naming them: the exporter says which part of a model cannot leave.
"""
from __future__ import annotations

import string
from collections.abc import Callable, Sequence

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
import numpy as np

OPSET = 15  # the newest opset Unity Sentis reads (7-15); onnxruntime and Unreal's NNE read it too


def require(module: str):
    """import_module(module), or a one-line JsoftError saying which extra installs it."""
    import importlib

    from jsoft.errors import JsoftError

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise JsoftError(f"{module} is not installed ({err}): pip install 'jsoft[export]'") from None


def _np_dtype_to_onnx(dtype):
    from onnx import helper

    return helper.np_dtype_to_tensor_dtype(np.dtype(dtype))


class _Builder:
    """Nodes and initializers of one graph; `const` de-duplicates initializers by identity."""

    def __init__(self):
        self.nodes, self.inits, self._const_names, self._count = [], [], {}, 0

    def fresh(self, hint: str) -> str:
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, value) -> str:
        from onnx import numpy_helper

        a = np.asarray(value)
        key = (id(value), a.dtype.str, a.shape) if a.size > 16 else (a.dtype.str, a.shape, a.tobytes())
        if key not in self._const_names:
            name = self.fresh("w" if a.size > 16 else "c")
            self.inits.append(numpy_helper.from_array(a.copy(order="C"), name))
            self._const_names[key] = (name, value)  # keep value alive so its id is not reused
        return self._const_names[key][0]

    def op(self, op_type: str, inputs: Sequence[str], n_out: int = 1, **attrs) -> str | list[str]:
        from onnx import helper

        outs = [self.fresh(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, **attrs))
        return outs[0] if n_out == 1 else outs


def _i64(values) -> np.ndarray:
    return np.asarray(values, np.int64)


_UNARY = {"neg": "Neg", "sin": "Sin", "cos": "Cos", "sqrt": "Sqrt", "tanh": "Tanh", "logistic": "Sigmoid",
          "exp": "Exp", "abs": "Abs", "copy": "Identity", "copy_p": "Identity"}
_BINARY = {"add": "Add", "sub": "Sub", "mul": "Mul", "div": "Div", "max": "Max", "min": "Min", "gt": "Greater",
           "ge": "GreaterOrEqual", "lt": "Less", "le": "LessOrEqual", "eq": "Equal", "and": "And", "or": "Or"}


def _atan2(b: _Builder, y: str, x: str, dtype) -> str:
    """atan2 from Atan (ONNX has no Atan2): the quadrant from the signs, 0 at the origin as in JAX."""
    zero, pi, half = (b.const(np.asarray(v, dtype)) for v in (0.0, np.pi, np.pi / 2))
    x_zero = b.op("Equal", [x, zero])
    a = b.op("Atan", [b.op("Div", [y, b.op("Where", [x_zero, b.const(np.asarray(1.0, dtype)), x])])])
    y_neg = b.op("Less", [y, zero])
    left = b.op("Where", [y_neg, b.op("Sub", [a, pi]), b.op("Add", [a, pi])])
    on_axis = b.op("Where", [y_neg, b.op("Neg", [half]), b.op("Where", [b.op("Greater", [y, zero]), half, zero])])
    return b.op("Where", [x_zero, on_axis, b.op("Where", [b.op("Less", [x, zero]), left, a])])


def _dot_general(b: _Builder, eqn, lhs: str, rhs: str) -> str:
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    ln, rn = eqn.invars[0].aval.ndim, eqn.invars[1].aval.ndim
    if not lb and tuple(lc) == (ln - 1,) and tuple(rc) == (0,) and rn <= 2:
        return b.op("MatMul", [lhs, rhs])  # the layers: x @ W
    letters = iter(string.ascii_lowercase)
    ls, rs = [next(letters) for _ in range(ln)], [None] * rn
    for i, j in zip(lc, rc):
        rs[j] = ls[i]
    for i, j in zip(lb, rb):
        rs[j] = ls[i]
    rs = [s or next(letters) for s in rs]
    out = [ls[i] for i in lb] + [ls[i] for i in range(ln) if i not in lc and i not in lb] + \
          [rs[j] for j in range(rn) if j not in rc and j not in rb]
    return b.op("Einsum", [lhs, rhs], equation=f"{''.join(ls)},{''.join(rs)}->{''.join(out)}")


def _gather(b: _Builder, eqn, data: str, idx: str) -> str:
    """The take_along_axis form of gather (batch dims leading, one indexed axis): GatherND with batch_dims."""
    dn = eqn.params["dimension_numbers"]
    nb = len(dn.operand_batching_dims)
    shape = eqn.invars[0].aval.shape
    ok = (tuple(dn.operand_batching_dims) == tuple(range(nb)) == tuple(dn.start_indices_batching_dims)
          and tuple(dn.collapsed_slice_dims) == tuple(dn.start_index_map) == tuple(range(nb, nb + len(dn.start_index_map)))
          and tuple(eqn.params["slice_sizes"][nb + len(dn.start_index_map):]) == shape[nb + len(dn.start_index_map):])
    if not ok:
        raise NotImplementedError(f"gather with {dn}")
    return b.op("GatherND", [data, b.op("Cast", [idx], to=_np_dtype_to_onnx(np.int64))], batch_dims=nb)


def _emit(b: _Builder, eqn, ins: list[str]) -> list[str]:
    """ONNX names of the outputs of one equation whose inputs are the graph values `ins`."""
    p, name = eqn.params, eqn.primitive.name
    aval = eqn.outvars[0].aval
    if name in _UNARY:
        return [b.op(_UNARY[name], ins)]
    if name in _BINARY:
        return [b.op(_BINARY[name], ins)]
    if name == "expm1":
        return [b.op("Sub", [b.op("Exp", ins), b.const(np.asarray(1.0, aval.dtype))])]
    if name == "integer_pow" and p["y"] == 2:
        return [b.op("Mul", [ins[0], ins[0]])]
    if name == "atan2":
        return [_atan2(b, ins[0], ins[1], aval.dtype)]
    if name == "select_n":
        if len(ins) != 3:
            raise NotImplementedError("select_n with more than two cases")
        pred = ins[0] if eqn.invars[0].aval.dtype == np.bool_ else b.op("Cast", [ins[0]], to=_np_dtype_to_onnx(np.bool_))
        return [b.op("Where", [pred, ins[2], ins[1]])]  # select_n picks cases[pred]: False -> the first
    if name == "convert_element_type":
        return [b.op("Cast", ins, to=_np_dtype_to_onnx(p["new_dtype"]))]
    if name == "reshape":
        return [b.op("Reshape", [ins[0], b.const(_i64(p["new_sizes"]))])]
    if name == "squeeze":
        return [b.op("Squeeze", [ins[0], b.const(_i64(p["dimensions"]))])]
    if name == "expand_dims":
        return [b.op("Unsqueeze", [ins[0], b.const(_i64(p["dimensions"]))])]
    if name == "broadcast_in_dim":
        src = eqn.invars[0].aval.shape
        mid = [1] * len(p["shape"])
        for i, d in enumerate(p["broadcast_dimensions"]):
            mid[d] = src[i]
        x = b.op("Reshape", [ins[0], b.const(_i64(mid))]) if tuple(mid) != tuple(src) else ins[0]
        return [b.op("Expand", [x, b.const(_i64(p["shape"]))]) if tuple(mid) != tuple(p["shape"]) else b.op("Identity", [x])]
    if name == "transpose":
        return [b.op("Transpose", ins, perm=list(p["permutation"]))]
    if name == "slice":
        n = len(p["start_indices"])
        steps = p["strides"] or (1,) * n
        return [b.op("Slice", [ins[0], b.const(_i64(p["start_indices"])), b.const(_i64(p["limit_indices"])),
                               b.const(_i64(range(n))), b.const(_i64(steps))])]
    if name == "concatenate":
        return [b.op("Concat", ins, axis=int(p["dimension"]))]
    if name == "stack":
        axes = b.const(_i64([p["axis"]]))
        return [b.op("Concat", [b.op("Unsqueeze", [x, axes]) for x in ins], axis=int(p["axis"]))]
    if name == "split":
        return b.op("Split", [ins[0], b.const(_i64(p["sizes"]))], n_out=len(p["sizes"]), axis=int(p["axis"])) \
            if len(p["sizes"]) > 1 else [b.op("Identity", ins)]
    if name == "reduce_sum":
        return [b.op("ReduceSum", [ins[0], b.const(_i64(p["axes"]))], keepdims=0)]
    if name in ("reduce_max", "reduce_min"):
        return [b.op("ReduceMax" if name == "reduce_max" else "ReduceMin", ins, axes=list(p["axes"]), keepdims=0)]
    if name in ("argmax", "argmin"):
        (axis,) = p["axes"]
        out = b.op("ArgMax" if name == "argmax" else "ArgMin", ins, axis=int(axis), keepdims=0)
        return [b.op("Cast", [out], to=_np_dtype_to_onnx(p["index_dtype"]))]
    if name == "dot_general":
        return [_dot_general(b, eqn, *ins)]
    if name == "gather":
        return [_gather(b, eqn, *ins)]
    if name == "clamp":
        return [b.op("Min", [b.op("Max", [ins[1], ins[0]]), ins[2]])]
    raise NotImplementedError(f"JAX primitive '{name}'")


def _sub_jaxpr(eqn):
    """The closed jaxpr of a call-like equation to inline (jit, custom_jvp_call, ...), else None."""
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        sub = eqn.params.get(key)
        if sub is not None and eqn.primitive.name in ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call",
                                                       "custom_vjp_call", "remat", "checkpoint"):
            return sub if hasattr(sub, "consts") else jcore.ClosedJaxpr(sub, ())
    return None


def _walk(b: _Builder, jaxpr, consts, env_in: list) -> list:
    """Values (np.ndarray for constants, str for graph values) of jaxpr's outputs given its inputs'."""
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return np.asarray(v.val, v.aval.dtype)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = np.asarray(c)
    for v, x in zip(jaxpr.invars, env_in):
        env[v] = x
    for eqn in jaxpr.eqns:
        vals = [read(v) for v in eqn.invars]
        sub = _sub_jaxpr(eqn)
        if sub is not None:
            outs = _walk(b, sub.jaxpr, sub.consts, vals)
        elif all(isinstance(x, np.ndarray) for x in vals):
            # Everything known at export time: evaluate now, store the result as a weight.
            res = eqn.primitive.bind(*(jnp.asarray(x) for x in vals), **eqn.params)
            outs = [np.asarray(r) for r in (res if eqn.primitive.multiple_results else [res])]
        else:
            outs = _emit(b, eqn, [x if isinstance(x, str) else b.const(x) for x in vals])
        for v, x in zip(eqn.outvars, outs):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def to_graph(fn: Callable, inputs: Sequence, in_names: Sequence[str], out_names: Sequence[str], *,
             graph_name: str = "jsoft", doc: str = ""):
    """onnx.ModelProto of fn(*inputs) (flat arrays in, a flat tuple or list of arrays out), weights inside."""
    require("onnx")
    from onnx import checker, helper

    closed = jax.make_jaxpr(fn)(*inputs)
    b = _Builder()
    outs = _walk(b, closed.jaxpr, closed.consts, list(in_names))
    for out, name in zip(outs, out_names):
        src = out if isinstance(out, str) else b.const(out)
        b.nodes.append(helper.make_node("Identity", [src], [name]))
    value = lambda n, a: helper.make_tensor_value_info(n, _np_dtype_to_onnx(a.dtype), list(a.shape))  # noqa: E731
    graph = helper.make_graph(b.nodes, graph_name, [value(n, np.asarray(x)) for n, x in zip(in_names, inputs)],
                              [value(n, v.aval) for n, v in zip(out_names, closed.jaxpr.outvars)], b.inits, doc_string=doc)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="jsoft",
                              ir_version=8)  # IR 8 is what opset 15 readers (onnxruntime >= 1.10) expect
    checker.check_model(model, full_check=True)
    return model
