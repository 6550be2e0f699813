"""The streaming frame as an ONNX model: (theta_t, trans_t, beta, carry) -> (carry, offsets), weights inside.

    jsoft.export.onnx(params, "soft.onnx", body=body)   # soft.onnx and soft.json (names, shapes, units)

The graph is `jsoft.stream_step` at the model's 60 fps for one avatar (pose encoder, causal descriptor,
GRU regressor, folded decoder), traced and written node by node by `jsoft.export.graph` at its opset.
Carry inputs start at zero (the carry of `jsoft.stream_init`); each frame's carry outputs are fed back
as the next frame's carry inputs (pairs in the JSON). docs/export.md has a game-loop driver.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from jsoft.errors import InputError

FORMAT = "jsoft-onnx-stream-1"


def check_exportable(params, where=None) -> None:
    """InputError (one line) naming the part a model lacks for the streaming graph."""
    if not isinstance(params, dict):
        raise InputError(where, f"params of type {type(params).__name__}", "a model param tree (jsoft.load)")
    for key, what in (("regressor", "the recurrent regressor"), ("soft_ae", "the soft-tissue decoder")):
        if key not in params:
            raise InputError(where, f"the model has no '{key}' params ({what}): a checkpoint of one network, not a "
                             "whole model", "a model.msgpack written by `regress`")
    if "pose_ae" not in params:
        raise InputError(where, "the model has no 'pose_ae' params (pose encoder): the raw-theta ablation is not "
                         "exported", "a model trained with the pose autoencoder (the default)")


def _names(tree, prefix: str) -> list[str]:
    return [prefix + "_".join(str(getattr(k, "key", k)) for k in path)
            for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def stream_graph(params, fps: float = 60.0):
    """(onnx.ModelProto, metadata dict) of the one-avatar streaming frame of `params` (see the module doc)."""
    import jsoft
    from jsoft.export.graph import OPSET, to_graph
    from jsoft.models import pose_ae, regressor

    check_exportable(params)
    params = jsoft.for_inference(params)
    carry = jsoft.stream_init(params)
    leaves, treedef = jax.tree_util.tree_flatten(carry)
    k, b = pose_ae.num_joints(params["pose_ae"]), regressor.num_betas(params["regressor"])
    args = [np.zeros((k, 3), np.float32), np.zeros((3,), np.float32), np.zeros((b,), np.float32)]
    args += [np.asarray(x) for x in leaves]
    carry_in = _names(carry, "carry_")
    carry_out = [n + "_out" for n in carry_in]
    in_names = ["theta", "trans", "beta"] + carry_in

    def frame(theta, trans, beta, *flat):
        new, offsets = jsoft.stream_step(params, jax.tree_util.tree_unflatten(treedef, flat), theta, trans, beta, fps)
        return (*jax.tree_util.tree_leaves(new), offsets)

    model = to_graph(frame, args, in_names, carry_out + ["offsets"], graph_name="jsoft_stream_step",
                     doc="jsoft.stream_step for one avatar: see the .json beside this file")
    io = lambda n, a: {"name": n, "shape": list(a.shape), "dtype": str(a.dtype)}  # noqa: E731
    v = jsoft.num_vertices(params)
    meta = {
        "format": FORMAT, "opset": OPSET, "fps": float(fps), "num_joints": k, "num_betas": b, "num_vertices": v,
        "inputs": [io(n, a) for n, a in zip(in_names, args)],
        "outputs": [io(n, a) for n, a in zip(carry_out, args[3:])] + [{"name": "offsets", "shape": [v, 3],
                                                                      "dtype": "float32"}],
        "carry": [{"input": i, "output": o} for i, o in zip(carry_in, carry_out)],
        "carry_start": "zeros (jsoft.stream_init): feed each frame's carry outputs back as the next frame's inputs",
        "units": {"theta": "axis-angle, radians, each joint relative to its parent, the body's joint order",
                  "trans": "root translation, metres, world frame (Y up, +Z forward)",
                  "beta": "shape parameters of the body (the first num_betas; the rest are not read)",
                  "offsets": "soft-tissue offsets, metres, rest space of the shaped body: add to the shaped rest "
                             "vertices before skinning (jsoft.skin's `offsets`)"},
        "frame_rate_note": f"one call per frame at {fps:g} fps: the derivative terms assume it",
    }
    return model, meta


def onnx(params, path: str | os.PathLike, *, body=None, fps: float = 60.0) -> tuple[Path, Path]:
    """Write the streaming frame of `params` to `path` (.onnx) and its metadata to the .json beside it.

    `body` (optional) adds the joint names in input order. Both files are written atomically after the
    graph is built and checked, so a refused or failed export leaves nothing behind. Returns both paths.
    """
    from jsoft.files import write_bytes, write_json

    path = Path(path)
    check_exportable(params, path)
    try:
        model, meta = stream_graph(params, fps)
    except NotImplementedError as err:
        raise InputError(path, f"the model holds a part ONNX export cannot express ({err})") from None
    if body is not None:
        meta["joint_names"] = list(body.joint_names)
    meta["file"] = path.name
    data = model.SerializeToString()
    meta["bytes"] = len(data)
    json_path = path.with_suffix(".json")
    write_bytes(path, data)
    write_json(json_path, meta)
    return path, json_path
