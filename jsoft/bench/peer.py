"""The same streaming frame outside JAX: onnxruntime (1 and 2 threads) and a PyTorch-eager twin.

Both run the graph `jsoft.export.onnx` writes (same weights, same operators): onnxruntime as a game
engine would, and PyTorch eager node by node, what a user re-implementing the network op by op gets
(each ONNX node one eager torch call). Each thunk threads the carry like `jsoft.stream_step`. Missing
packages give a skip line instead of a thunk: `.[export]` brings onnx and onnxruntime, `.[peer]` torch.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _session(model_bytes: bytes, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])


def _frame_thunk(run: Callable[[dict], dict], meta: dict, inputs: dict) -> Callable[[], int]:
    """A thunk for `timing.interleaved`: one frame of `run` (feeds -> outputs by name), carry fed back."""
    feeds = {i["name"]: np.zeros(i["shape"], i["dtype"]) for i in meta["inputs"][3:]}
    cell = [feeds]

    def thunk():
        out = run({**inputs, **cell[0]})
        cell[0] = {c["input"]: out[c["output"]] for c in meta["carry"]}
        return 1
    return thunk


def onnx_thunks(model, meta: dict, inputs: dict, threads=(1, 2)) -> dict[str, Callable[[], int]]:
    """{"onnx_1_thread": thunk, "onnx_2_threads": ...} of the exported frame in onnxruntime."""
    data = model.SerializeToString()
    out = {}
    for n in threads:
        sess = _session(data, n)
        names = [o.name for o in sess.get_outputs()]
        out[f"onnx_{n}_thread{'s' if n > 1 else ''}"] = _frame_thunk(
            lambda feeds, s=sess, names=names: dict(zip(names, s.run(None, feeds))), meta, inputs)
    return out


# ---------------------------------------------------------------------------------------------
# the PyTorch-eager twin: each ONNX node as one eager torch call, constants as torch tensors

def _torch_node(node, consts: dict) -> Callable:
    """f(*input tensors) -> output tensor(s) of one ONNX node, attributes and constant inputs read once."""
    import torch
    from onnx import helper

    a = {x.name: helper.get_attribute_value(x) for x in node.attribute}
    op = node.op_type
    c = [consts.get(i) for i in node.input]
    simple = {"Add": torch.add, "Sub": torch.sub, "Mul": torch.mul, "Div": torch.div, "Max": torch.maximum,
              "Min": torch.minimum, "Greater": torch.gt, "GreaterOrEqual": torch.ge, "Less": torch.lt,
              "LessOrEqual": torch.le, "Equal": torch.eq, "Neg": torch.neg, "Sin": torch.sin, "Cos": torch.cos,
              "Sqrt": torch.sqrt, "Tanh": torch.tanh, "Sigmoid": torch.sigmoid, "Exp": torch.exp, "Abs": torch.abs,
              "Atan": torch.atan, "MatMul": torch.matmul, "Where": torch.where, "And": torch.logical_and,
              "Or": torch.logical_or, "Identity": lambda x: x}
    if op in simple:
        return simple[op]
    ints = lambda k: [int(v) for v in np.asarray(c[k].numpy()).ravel()]  # noqa: E731 - a constant input's ints
    if op == "Reshape":
        shape = ints(1)
        return lambda x, _: x.reshape(shape)
    if op == "Squeeze":
        dims = tuple(ints(1))
        return lambda x, _: x.squeeze(dims) if dims else x
    if op == "Unsqueeze":
        (dim,) = ints(1)
        return lambda x, _: x.unsqueeze(dim)
    if op == "Expand":
        shape = ints(1)
        return lambda x, _: x.expand(shape)
    if op == "Transpose":
        perm = list(a["perm"])
        return lambda x: x.permute(perm)
    if op == "Slice":
        starts, ends, axes, steps = ints(1), ints(2), ints(3), ints(4)
        index = [slice(None)] * (max(axes) + 1)
        for s, e, ax, st in zip(starts, ends, axes, steps):
            index[ax] = slice(s, e, st)
        index = tuple(index)
        return lambda x, *_: x[index]
    if op == "Concat":
        axis = a["axis"]
        return lambda *xs: torch.cat(xs, axis)
    if op == "Split":
        sizes, axis = ints(1), a["axis"]
        return lambda x, _: torch.split(x, sizes, axis)
    if op == "ReduceSum":
        dims = tuple(ints(1))
        return lambda x, _: x.sum(dims, keepdim=bool(a.get("keepdims", 1)))
    if op == "ArgMax":
        return lambda x: x.argmax(a["axis"], keepdim=bool(a.get("keepdims", 1)))
    if op == "Cast":
        dtype = {1: torch.float32, 6: torch.int32, 7: torch.int64, 9: torch.bool}[a["to"]]
        return lambda x: x.to(dtype)
    if op == "Einsum":
        eq = a["equation"].decode() if isinstance(a["equation"], bytes) else a["equation"]
        return lambda *xs: torch.einsum(eq, *xs)
    if op == "GatherND" and a.get("batch_dims") == 1:
        return lambda x, i: torch.stack([x[b][tuple(i[b].reshape(-1, i.shape[-1]).T)] for b in range(x.shape[0])]
                                        ).reshape(i.shape[:-1] + x.shape[1 + i.shape[-1]:])
    raise NotImplementedError(f"ONNX op {op} in the PyTorch twin")


def torch_twin(model) -> Callable[[dict], dict]:
    """run(feeds: name -> array) -> outputs by name: the ONNX graph evaluated node by node in PyTorch eager."""
    import torch
    from onnx import numpy_helper

    consts = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    nodes = [(_torch_node(n, consts), list(n.input), list(n.output)) for n in model.graph.node]
    outputs = [o.name for o in model.graph.output]

    @torch.inference_mode()
    def run(feeds: dict) -> dict:
        env = dict(consts)
        env.update({k: torch.from_numpy(np.array(v)) for k, v in feeds.items()})  # a writable copy
        for fn, ins, outs in nodes:
            res = fn(*(env[i] for i in ins))
            if len(outs) == 1:
                env[outs[0]] = res
            else:
                env.update(zip(outs, res))
        return {k: env[k].numpy() for k in outputs}
    return run


def peer_thunks(params, inputs: dict, progress: Callable[[str], None] = print) -> tuple[dict, dict]:
    """(thunks by name, skipped: reason by name) for onnxruntime 1 / 2 threads and the PyTorch twin."""
    from jsoft.export.to_onnx import stream_graph

    skipped: dict[str, str] = {}
    try:
        import onnxruntime  # noqa: F401

        model, meta = stream_graph(params)
    except Exception as err:  # noqa: BLE001 - a missing package or a model it cannot express: say which
        reason = f"skipped: {type(err).__name__}: {err}"
        progress(f"  onnxruntime and PyTorch: {reason}")
        return {}, {"onnx": reason, "torch": reason}
    thunks = onnx_thunks(model, meta, inputs)
    try:
        import torch

        torch.set_num_threads(1)  # one avatar: one core, as onnxruntime's 1-thread session
        thunks["torch_eager"] = _frame_thunk(torch_twin(model), meta, inputs)
    except ImportError as err:
        skipped["torch"] = f"skipped: torch not installed ({err}); pip install 'jsoft[peer]'"
        progress(f"  PyTorch twin {skipped['torch']}")
    return thunks, skipped
