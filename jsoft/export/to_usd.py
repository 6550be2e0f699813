"""An animated body as USD (usd-core): one Mesh with time-sampled points, normals, extent and |Delta| in mm.

    jsoft.export.usd("walk.usdc", verts (T, V, 3), faces (F, 3), offsets (T, V, 3), fps=60.0)

Stage metadata: metersPerUnit = 1 (jsoft's metres, nothing converted), upAxis = Y, timeCodesPerSecond =
framesPerSecond = fps, frames 0 .. T-1. The default prim /Body (an Xform) holds /Body/Mesh, a triangle
mesh (subdivisionScheme none) with per-vertex normals and the float primvar `softOffsetMm` (vertex
interpolation), the magnitude of the soft-tissue offset of each vertex in millimetres, for colour maps.
.usda writes text, .usd / .usdc the binary crate format. The file is written atomically.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from jsoft.errors import InputError

SUFFIXES = (".usd", ".usda", ".usdc")
PRIMVAR = "softOffsetMm"


def stage(verts, faces, offsets, fps: float = 60.0, normals=None):
    """The Usd.Stage in memory (see the module doc); verts, offsets (T, V, 3) metres, faces (F, 3)."""
    from jsoft.export.graph import require

    require("pxr")
    from pxr import Sdf, Usd, UsdGeom, Vt

    from jsoft.viz.export import _faces, _vertices, vertex_normals

    verts = _vertices(verts, "usd export", ndim=3)
    faces = _faces(faces, verts.shape[1], "usd export")
    mag = 1000.0 * np.linalg.norm(np.asarray(offsets, np.float32), axis=-1)
    if mag.shape != verts.shape[:2]:
        raise InputError("usd export", f"offsets of shape {np.shape(offsets)}", f"(T, V, 3) = {(*verts.shape,)}")
    normals = vertex_normals(verts, faces) if normals is None else np.asarray(normals, np.float32)
    st = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(st, 1.0)
    st.SetTimeCodesPerSecond(fps)
    st.SetFramesPerSecond(fps)
    st.SetStartTimeCode(0)
    st.SetEndTimeCode(len(verts) - 1)
    root = UsdGeom.Xform.Define(st, "/Body")
    st.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(st, "/Body/Mesh")
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32).ravel()))
    points, extent, normal = mesh.CreatePointsAttr(), mesh.CreateExtentAttr(), mesh.CreateNormalsAttr()
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    soft = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(PRIMVAR, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
    soft.GetAttr().SetDocumentation("|soft-tissue offset| per vertex, millimetres (rest space)")
    lo, hi = verts.min(1), verts.max(1)
    for t in range(len(verts)):
        code = Usd.TimeCode(t)
        points.Set(Vt.Vec3fArray.FromNumpy(verts[t]), code)
        normal.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals[t])), code)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo[t], hi[t]])), code)
        soft.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(mag[t])), code)
    return st


def usd(path: str | os.PathLike, verts, faces, offsets, fps: float = 60.0, normals=None) -> Path:
    """Write the animated mesh to `path` (.usd / .usdc binary, .usda text) atomically; returns the path."""
    from jsoft.files import write_bytes

    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(path, f"suffix {path.suffix!r}", " / ".join(SUFFIXES))
    st = stage(verts, faces, offsets, fps, normals)
    with tempfile.TemporaryDirectory() as tmp:  # USD writes files, not bytes: export there, then copy atomically
        tmp_file = Path(tmp) / ("stage" + path.suffix.lower())
        if not st.GetRootLayer().Export(os.fspath(tmp_file)):
            raise InputError(path, "usd-core could not write the stage")
        write_bytes(path, tmp_file.read_bytes())
    return path


def validate(path: str | os.PathLike) -> list[str]:
    """Every registered USD validator (`UsdValidation`, what `usdchecker` runs; it replaced
    `UsdUtils.ComplianceChecker` in recent usd-core) on the file: one 'name: message' per error."""
    from jsoft.export.graph import require

    require("pxr")
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(os.fspath(path)))
    return [f"{e.GetName()}: {e.GetMessage()}" for e in errors]
