"""Models and animations for other engines: the streaming network as ONNX, animated meshes as USD.

    import jsoft.export
    jsoft.export.onnx(params, "soft.onnx", body=body)            # + soft.json: names, shapes, units
    jsoft.export.usd("walk.usdc", verts, faces, offsets, fps=60)  # time-sampled points, normals, |Delta|

Both need optional packages (`pip install jsoft[export]`: onnx, onnxruntime, usd-core); importing
this package does not. Mesh caches (OBJ / PLY / PC2 / glTF) stay in `jsoft.viz.export`. docs/export.md
shows how an engine drives the ONNX frame.
"""
from jsoft.export.to_onnx import onnx
from jsoft.export.to_usd import usd

__all__ = ["onnx", "usd"]
