"""Exports of animated meshes that other tools open: OBJ / PLY sequences, PC2 point caches, glTF 2.0.

    write_sequence("out/ply", verts, faces, colors=offset_colors(offsets, vmax))  # frame_00000.ply, ...
    write_obj("out/rest.obj", rest, faces); write_pc2("out/body.pc2", verts)  # Blender Mesh Cache
    write_glb("out/body.glb", verts, faces, fps=60.0)                          # any glTF viewer

Pure NumPy; every file is written atomically (a temp file in the same folder, then os.replace), and
every reader raises `jsoft.errors.InputError` naming the file on malformed input.

Units and axes: nothing is converted. Vertices stay in jsoft's frame (metres, Y up, +Z forward: the
body faces +Z), which is also glTF's convention and the usual OBJ / PLY one (Y up). Times are seconds
in glTF (frame t at t / fps); PC2 counts frames (start frame 0, one sample per frame at the
sequence's fps, which PC2 cannot store: the `export` stage writes it to export.json beside it).

Blender (the C++ OBJ importer of 3.2+ applies its axis conversion to the OBJECT's rotation, not to the
mesh data): import rest.obj with the default axes (Forward -Z, Up Y), add a Mesh Cache modifier, format
PC2, and leave its Axis Conversion at the defaults (Forward +Y, Up +Z: no conversion, the cache is in
the same space as the imported mesh data). With the legacy Python importer (`import_scene.obj`, which
bakes the conversion into the vertices) tick "Keep Vert Order" and set the modifier's Forward -Z, Up +Y.
In the modifier's default Frame time mode, scene frame f shows sample f - frame_start: set the
modifier's Frame Start to 1 for a scene that starts at frame 1, and the scene frame rate to the fps.

glTF layout (why): glTF has no vertex cache, so each frame is a morph target (POSITION and NORMAL
deltas from the chunk's first frame) and a weights animation switches them on in turn: LINEAR
interpolation of one-hot weights between neighbouring keys is exactly a linear blend of the two frames'
vertices, so players show the sequence at its true timing at any display rate. Viewers keep a mesh's
morph targets in one GPU texture array (three.js, Babylon.js), and WebGL 2 only guarantees 256 layers,
so long sequences are split into chunks of at most `MAX_TARGETS` targets: one node and mesh per chunk,
its visibility switched by a STEP animation of the node's scale (1 inside its time window, 0 outside).
"""
from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jsoft.errors import InputError
from jsoft.files import write_bytes

MAX_TARGETS = 255  # morph targets per glTF mesh: WebGL 2 guarantees 256 texture-array layers
PC2_MAGIC = b"POINTCACHE2\0"
PC2_HEADER = struct.Struct("<12siiffi")  # magic, version, numPoints, startFrame, sampleRate, numSamples

# matplotlib's viridis at 17 evenly spaced stops (sRGB in [0, 1]), so colouring needs no matplotlib.
_VIRIDIS = np.array([
    [0.267, 0.0049, 0.3294], [0.2823, 0.095, 0.4173], [0.2788, 0.1755, 0.4834], [0.259, 0.2515, 0.5247],
    [0.2297, 0.3224, 0.5457], [0.1994, 0.3876, 0.5546], [0.1727, 0.4488, 0.5579], [0.149, 0.5081, 0.5572],
    [0.1276, 0.5669, 0.5506], [0.1206, 0.6258, 0.5335], [0.1579, 0.6838, 0.5017], [0.2461, 0.7389, 0.452],
    [0.3692, 0.7889, 0.3829], [0.516, 0.8312, 0.2943], [0.6785, 0.8637, 0.1895], [0.8456, 0.8873, 0.0997],
    [0.9932, 0.9062, 0.1439]])


# ---------------------------------------------------------------------------------------------
# checks and colours

def _vertices(v, where: str, ndim: int = 2) -> np.ndarray:
    v = np.asarray(v, np.float32)
    if v.ndim != ndim or v.shape[-1] != 3:
        shape = "(V, 3)" if ndim == 2 else "(T, V, 3)"
        raise InputError(where, f"vertices of shape {v.shape}", f"an array {shape}")
    if v.shape[-2] == 0 or (ndim == 3 and v.shape[0] == 0):
        raise InputError(where, f"vertices of shape {v.shape} are empty", "at least one frame and one vertex")
    if not np.all(np.isfinite(v)):
        raise InputError(where, "vertices contain NaN or infinity", "finite coordinates")
    return v


def _faces(f, num_vertices: int, where: str) -> np.ndarray:
    f = np.asarray(f)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(where, f"faces of shape {f.shape} and dtype {f.dtype}", "integer triangles (F, 3)")
    if f.size and (f.min() < 0 or f.max() >= num_vertices):
        raise InputError(where, f"faces index vertices {f.min()}..{f.max()}", f"indices in 0..{num_vertices - 1}")
    return f.astype(np.int64)


def colormap(values, vmin: float = 0.0, vmax: float | None = None) -> np.ndarray:
    """Scalars (...,) -> uint8 sRGB colours (..., 3) on viridis, clipped to [vmin, vmax] (vmax: the max)."""
    values = np.asarray(values, np.float64)
    if vmax is None:
        vmax = float(values.max()) if values.size else 1.0
    t = np.clip((values - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(np.floor(t).astype(np.int64), len(_VIRIDIS) - 2)
    w = (t - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - w) + _VIRIDIS[i + 1] * w
    return np.round(rgb * 255).astype(np.uint8)


def offset_magnitude(offsets) -> np.ndarray:
    """Per-vertex length (..., V) of offsets (..., V, 3), in the offsets' units."""
    return np.linalg.norm(np.asarray(offsets, np.float32), axis=-1)


def offset_colors(offsets, vmax: float | None = None) -> np.ndarray:
    """uint8 colours (..., V, 3) of the offset magnitudes of (..., V, 3), 0 -> dark blue, vmax -> yellow.

    Pass one `vmax` for a whole sequence (e.g. `robust_max(offsets)`) so colours compare across frames.
    """
    return colormap(offset_magnitude(offsets), 0.0, robust_max(offsets) if vmax is None else vmax)


def robust_max(offsets, q: float = 99.0) -> float:
    """The q-th percentile of the offset magnitudes of (..., V, 3): a colour-scale top that one outlier
    vertex does not set (floored at 1e-6 so a zero sequence still has a scale)."""
    mag = offset_magnitude(offsets)
    return max(float(np.percentile(mag, q)) if mag.size else 0.0, 1e-6)


def vertex_normals(vertices, faces, chunk: int = 64) -> np.ndarray:
    """Unit area-weighted vertex normals (..., V, 3) of vertices (..., V, 3); +Y for unused vertices."""
    v = np.asarray(vertices, np.float32)
    lead, nv = v.shape[:-2], v.shape[-2]
    v = v.reshape(-1, nv, 3)
    f = np.asarray(faces, np.int64)
    corner = f.reshape(-1)  # vertex of each face corner, face-major like np.repeat(face_normals, 3)
    order = np.argsort(corner, kind="stable")
    starts = np.flatnonzero(np.r_[True, corner[order][1:] != corner[order][:-1]]) if corner.size else corner
    used = corner[order][starts]
    out = np.empty_like(v)
    for s in range(0, len(v), chunk):  # bounded memory for long sequences
        x = v[s:s + chunk].astype(np.float64)
        fn = np.cross(x[:, f[:, 1]] - x[:, f[:, 0]], x[:, f[:, 2]] - x[:, f[:, 0]])
        n = np.zeros_like(x)
        if corner.size:
            n[:, used] = np.add.reduceat(np.repeat(fn, 3, axis=1)[:, order], starts, axis=1)
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        out[s:s + chunk] = np.where(length > 1e-20, n / np.maximum(length, 1e-30), np.array([0.0, 1.0, 0.0]))
    return out.reshape(lead + (nv, 3))


# ---------------------------------------------------------------------------------------------
# OBJ

def obj_text(vertices, faces, *, name: str = "jsoft_body", comment: str | None = None) -> str:
    """Wavefront OBJ text: one object, `v` lines (9 significant digits: float32 round-trips), 1-based
    triangles, smooth shading on. Vertex order is kept (what Blender's Mesh Cache modifier needs)."""
    v = _vertices(vertices, "<obj>")
    f = _faces(faces, len(v), "<obj>")
    head = [f"# {line}" for line in (comment or "").splitlines()]
    head += ["# jsoft export: metres, Y up, +Z forward", f"o {name}"]
    vs = "\n".join(f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v.tolist())
    fs = "\n".join(f"f {a} {b} {c}" for a, b, c in (f + 1).tolist())
    return "\n".join(head) + "\n" + vs + "\ns 1\n" + fs + "\n"


def write_obj(path, vertices, faces, *, name: str = "jsoft_body", comment: str | None = None) -> Path:
    """Write a triangle mesh (V, 3), (F, 3) as OBJ, atomically. Returns the path."""
    write_bytes(path, obj_text(vertices, faces, name=name, comment=comment).encode())
    return Path(path)


def read_obj(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and triangles (F, 3) int32 of an OBJ file (polygons fan-triangulated;
    texture and normal indices, groups and materials ignored; negative indices resolved)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read ({err})", "an OBJ text file") from None
    verts, faces = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(parts) < 4:
                    raise ValueError("fewer than 3 coordinates")
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) for p in parts[1:]]
                if len(idx) < 3:
                    raise ValueError("a face with fewer than 3 vertices")
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
        except ValueError as err:
            raise InputError(path, f"line {lineno}: {err}", "'v x y z' and 'f i j k' lines") from None
    v = np.asarray(verts, np.float32).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(path, f"a face uses vertex {f.max() + 1} of {len(v)}", "indices within the vertex list")
    return v, f.astype(np.int32)


# ---------------------------------------------------------------------------------------------
# PLY

def ply_bytes(vertices, faces, colors=None) -> bytes:
    """Binary little-endian PLY: float x y z (+ uchar red green blue), faces as uchar-count int lists."""
    v = _vertices(vertices, "<ply>")
    f = _faces(faces, len(v), "<ply>")
    head = ["ply", "format binary_little_endian 1.0", "comment jsoft export: metres, Y up, +Z forward",
            f"element vertex {len(v)}", "property float x", "property float y", "property float z"]
    fields = [("xyz", "<f4", (3,))]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (len(v), 3) or colors.dtype != np.uint8:
            raise InputError("<ply>", f"colours of shape {colors.shape}, dtype {colors.dtype}", f"uint8 ({len(v)}, 3)")
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("rgb", "u1", (3,)))
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=fields)
    vert["xyz"] = v
    if colors is not None:
        vert["rgb"] = colors
    face = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = f
    return ("\n".join(head) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_ply(path, vertices, faces, colors=None) -> Path:
    """Write a triangle mesh as binary PLY with optional uint8 per-vertex colours (V, 3), atomically."""
    write_bytes(path, ply_bytes(vertices, faces, colors))
    return Path(path)


def read_ply(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices (V, 3) float32, triangles (F, 3) int32, colours (V, 3) uint8 or None) of a binary
    little-endian PLY with float x y z [uchar red green blue] vertices and uchar/int triangle lists
    (the layout `write_ply` writes)."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err})", "a PLY file") from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(path, "no PLY header", "'ply' ... 'end_header'")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(path, "not a binary little-endian PLY", "format binary_little_endian 1.0")
    counts = {ln.split()[1]: int(ln.split()[2]) for ln in header if ln.startswith("element ")}
    props = [ln.split()[-1] for ln in header if ln.startswith("property ") and "list" not in ln]
    has_rgb = props[3:6] == ["red", "green", "blue"]
    if props[:3] != ["x", "y", "z"] or len(props) != (6 if has_rgb else 3):
        raise InputError(path, f"vertex properties {props}", "float x y z [uchar red green blue]")
    nv, nf = counts.get("vertex", 0), counts.get("face", 0)
    vdt = [("xyz", "<f4", (3,))] + ([("rgb", "u1", (3,))] if has_rgb else [])
    fdt = [("n", "u1"), ("idx", "<i4", (3,))]
    body = data[end + len(b"end_header\n"):]
    need = nv * np.dtype(vdt).itemsize + nf * np.dtype(fdt).itemsize
    if len(body) != need:
        raise InputError(path, f"{len(body)} bytes of data", f"{need} for {nv} vertices and {nf} triangles")
    vert = np.frombuffer(body, vdt, nv)
    face = np.frombuffer(body, fdt, nf, offset=nv * np.dtype(vdt).itemsize)
    if nf and np.any(face["n"] != 3):
        raise InputError(path, "a face that is not a triangle", "triangles")
    return vert["xyz"].copy(), face["idx"].astype(np.int32), (vert["rgb"].copy() if has_rgb else None)


def write_sequence(folder, vertices, faces, colors=None, *, fmt: str = "ply", prefix: str = "frame",
                   progress: Callable[[int], None] | None = None) -> list[Path]:
    """One mesh file per frame, `folder/{prefix}_{t:05d}.{fmt}`: vertices (T, V, 3), optional uint8
    colours (T, V, 3) (PLY only). Returns the paths in frame order; progress(n) after each frame written."""
    v = _vertices(vertices, str(folder), ndim=3)
    f = _faces(faces, v.shape[1], str(folder))
    if fmt not in ("ply", "obj"):
        raise InputError(None, f"sequence format {fmt!r}", "'ply' or 'obj'")
    if colors is not None and fmt == "obj":
        raise InputError(None, "colours for an OBJ sequence", "PLY for per-vertex colours")
    paths = []
    for t in range(len(v)):
        path = Path(folder) / f"{prefix}_{t:05d}.{fmt}"
        if fmt == "ply":
            write_ply(path, v[t], f, None if colors is None else colors[t])
        else:
            write_obj(path, v[t], f, name=f"{prefix}_{t:05d}")
        paths.append(path)
        if progress is not None:
            progress(t + 1)
    return paths


# ---------------------------------------------------------------------------------------------
# PC2 point cache

def pc2_bytes(vertices, start_frame: float = 0.0, sample_rate: float = 1.0) -> bytes:
    """PC2 point cache of vertices (T, V, 3): the 32-byte header ('POINTCACHE2\\0', version 1, numPoints,
    startFrame, sampleRate = frames between samples, numSamples; little-endian) then float32 x y z per
    point per sample."""
    v = _vertices(vertices, "<pc2>", ndim=3)
    head = PC2_HEADER.pack(PC2_MAGIC, 1, v.shape[1], float(start_frame), float(sample_rate), v.shape[0])
    return head + v.astype("<f4").tobytes()


def write_pc2(path, vertices, start_frame: float = 0.0, sample_rate: float = 1.0) -> Path:
    """Write a PC2 point cache (see `pc2_bytes`) atomically. Returns the path."""
    write_bytes(path, pc2_bytes(vertices, start_frame, sample_rate))
    return Path(path)


def read_pc2(path) -> tuple[np.ndarray, dict]:
    """(vertices (T, V, 3) float32, header {"version", "points", "start_frame", "sample_rate", "samples"})."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err})", "a PC2 point cache") from None
    if len(data) < PC2_HEADER.size or not data.startswith(PC2_MAGIC):
        raise InputError(path, "no PC2 header", "a file starting with 'POINTCACHE2\\0'")
    _, version, points, start, rate, samples = PC2_HEADER.unpack_from(data)
    need = PC2_HEADER.size + samples * points * 12
    if points < 0 or samples < 0 or len(data) != need:
        raise InputError(path, f"{len(data)} bytes for {samples} samples of {points} points", f"{need} bytes")
    v = np.frombuffer(data, "<f4", samples * points * 3, PC2_HEADER.size).reshape(samples, points, 3)
    header = {"version": version, "points": points, "start_frame": start, "sample_rate": rate, "samples": samples}
    return v.astype(np.float32), header


# ---------------------------------------------------------------------------------------------
# glTF 2.0 binary

class _Bin:
    """The GLB binary chunk under construction: 4-byte aligned buffer views and their accessors."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, target: int | None = None, minmax: bool = False) -> int:
        array = np.ascontiguousarray(array)
        ctype = {np.dtype("float32"): 5126, np.dtype("uint32"): 5125, np.dtype("uint16"): 5123}[array.dtype]
        data = array.astype(array.dtype.newbyteorder("<")).tobytes()
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(data)) % 4
        self.chunks.append(data + b"\0" * pad)
        self.size += len(data) + pad
        width = {"SCALAR": 1, "VEC3": 3}[kind]
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": array.size // width, "type": kind}
        if minmax:
            flat = array.reshape(-1, width)
            acc["min"] = [v.item() for v in flat.min(0)]
            acc["max"] = [v.item() for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _chunks(frames: int, max_targets: int) -> list[tuple[int, int]]:
    """Frame ranges [a, b] (inclusive) of the morph chunks; consecutive chunks share their boundary frame."""
    if frames == 1:
        return [(0, 0)]
    out, a = [], 0
    while a < frames - 1:
        b = min(a + max_targets, frames - 1)
        out.append((a, b))
        a = b
    return out


def glb_bytes(vertices, faces, fps: float = 60.0, *, normals: bool = True, interpolation: str = "LINEAR",
              color=(0.72, 0.74, 0.80), name: str = "jsoft_body", max_targets: int = MAX_TARGETS,
              extras: dict | None = None) -> bytes:
    """A binary glTF 2.0 animation of vertices (T, V, 3) metres (Y up, +Z forward: glTF's own frame).

    Layout (module docstring): chunks of at most `max_targets` + 1 frames; per chunk one node and one
    mesh whose base is the chunk's first frame and whose morph targets are the other frames (POSITION
    deltas, and NORMAL deltas with `normals`); one animation "sequence" with a weights channel per chunk
    (`interpolation` "LINEAR" or "STEP", keys at t / fps seconds) and, when there are several chunks, a
    STEP scale channel per chunk that shows it only inside its own time window.
    """
    v = _vertices(vertices, "<glb>", ndim=3)
    f = _faces(faces, v.shape[1], "<glb>")
    if interpolation not in ("LINEAR", "STEP"):
        raise InputError(None, f"glTF interpolation {interpolation!r}", "'LINEAR' or 'STEP'")
    if not fps > 0:
        raise InputError(None, f"fps = {fps}", "a positive frame rate")
    if max_targets < 1:
        raise InputError(None, f"max_targets = {max_targets}", "at least 1")
    num_frames = v.shape[0]
    n = vertex_normals(v, f) if normals else None
    times = (np.arange(num_frames, dtype=np.float64) / fps).astype(np.float32)
    b = _Bin()
    index_type = np.uint16 if v.shape[1] <= 65535 else np.uint32
    indices = b.add(f.astype(index_type).reshape(-1), "SCALAR", target=34963)
    chunks = _chunks(num_frames, max_targets)
    material = {"name": "clay", "pbrMetallicRoughness": {
        "baseColorFactor": [float(c) for c in color] + [1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}
    meshes, nodes, samplers, channels = [], [], [], []
    for c, (a, z) in enumerate(chunks):
        attrs = {"POSITION": b.add(v[a], "VEC3", 34962, minmax=True)}
        if normals:
            attrs["NORMAL"] = b.add(n[a], "VEC3", 34962)
        targets = []
        for t in range(a + 1, z + 1):
            tgt = {"POSITION": b.add(v[t] - v[a], "VEC3", 34962, minmax=True)}
            if normals:
                tgt["NORMAL"] = b.add(n[t] - n[a], "VEC3", 34962)
            targets.append(tgt)
        prim = {"attributes": attrs, "indices": indices, "material": 0, "mode": 4}
        mesh = {"name": f"{name}_{c}", "primitives": [prim]}
        if targets:
            prim["targets"] = targets
            mesh["weights"] = [0.0] * len(targets)
            mesh["extras"] = {"targetNames": [f"frame_{t:05d}" for t in range(a + 1, z + 1)]}
            w = np.zeros((z - a + 1, len(targets)), np.float32)
            w[np.arange(1, z - a + 1), np.arange(len(targets))] = 1.0
            inp = b.add(times[a:z + 1], "SCALAR", minmax=True)
            samplers.append({"input": inp, "output": b.add(w.reshape(-1), "SCALAR"), "interpolation": interpolation})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": c, "path": "weights"}})
        if len(chunks) > 1:
            # Visible in [t_a, t_z) (the last chunk from t_a on): a STEP track of the node's scale.
            keys, vals = [0.0], [1.0 if c == 0 else 0.0]
            if c > 0:
                keys.append(float(times[a]))
                vals.append(1.0)
            if c < len(chunks) - 1:
                keys.append(float(times[z]))
                vals.append(0.0)
            inp = b.add(np.asarray(keys, np.float32), "SCALAR", minmax=True)
            out = b.add(np.repeat(np.asarray(vals, np.float32), 3), "VEC3")
            samplers.append({"input": inp, "output": out, "interpolation": "STEP"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": c, "path": "scale"}})
        meshes.append(mesh)
        node = {"name": f"{name}_{c}", "mesh": c}
        if len(chunks) > 1 and c > 0:
            node["scale"] = [0.0, 0.0, 0.0]
        nodes.append(node)
    info = {"fps": float(fps), "frames": int(num_frames), "units": "m", "up": "+y", "forward": "+z"}
    info.update(extras or {})
    gltf = {
        "asset": {"version": "2.0", "generator": "jsoft.viz.export"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": [material],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": b.size}],
        "extras": info,
    }
    if channels:
        gltf["animations"] = [{"name": "sequence", "samplers": samplers, "channels": channels}]
    blob = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    blob += b" " * ((-len(blob)) % 4)
    binary = b"".join(b.chunks)
    total = 12 + 8 + len(blob) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(blob), 0x4E4F534A) + blob
            + struct.pack("<II", len(binary), 0x004E4942) + binary)


def write_glb(path, vertices, faces, fps: float = 60.0, **kwargs) -> Path:
    """Write `glb_bytes(vertices, faces, fps, **kwargs)` atomically. Returns the path."""
    write_bytes(path, glb_bytes(vertices, faces, fps, **kwargs))
    return Path(path)


def read_glb(path) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a .glb file, with the container checked (magic, version, lengths)."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err})", "a .glb file") from None
    if len(data) < 20:
        raise InputError(path, f"{len(data)} bytes", "a GLB header and a JSON chunk")
    magic, version, total = struct.unpack_from("<III", data)
    if magic != 0x46546C67 or version != 2 or total != len(data):
        raise InputError(path, f"GLB header magic {magic:#x}, version {version}, length {total} of {len(data)}",
                         "'glTF', version 2 and the file's length")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != 0x4E4F534A or 20 + jlen > len(data):
        raise InputError(path, "the first chunk is not JSON", "a JSON chunk first")
    gltf = json.loads(data[20:20 + jlen].decode("utf-8"))
    rest = 20 + jlen
    binary = b""
    if rest + 8 <= len(data):
        blen, btype = struct.unpack_from("<II", data, rest)
        if btype != 0x004E4942 or rest + 8 + blen > len(data):
            raise InputError(path, "a bad BIN chunk", "a BIN chunk after the JSON chunk")
        binary = data[rest + 8:rest + 8 + blen]
    return gltf, binary


def _accessor(gltf: dict, binary: bytes, index: int) -> np.ndarray:
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {5126: "<f4", 5125: "<u4", 5123: "<u2"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    out = np.frombuffer(binary, dtype, acc["count"] * width, start)
    return out.reshape(acc["count"], width) if width > 1 else out


def glb_frames(path) -> tuple[np.ndarray, np.ndarray, float]:
    """Play back a .glb written by `write_glb` at its keys: (vertices (T, V, 3), faces (F, 3), fps).

    Each frame is the visible chunk's base POSITION plus its weighted morph deltas at the key's weights;
    a check that the file animates what was exported.
    """
    gltf, binary = read_glb(path)
    fps = float(gltf.get("extras", {}).get("fps", 60.0))
    frames = []
    faces = None
    anim = (gltf.get("animations") or [{"channels": [], "samplers": []}])[0]
    weights_of = {ch["target"]["node"]: anim["samplers"][ch["sampler"]] for ch in anim["channels"]
                  if ch["target"]["path"] == "weights"}
    for c, node in enumerate(gltf["nodes"]):
        prim = gltf["meshes"][node["mesh"]]["primitives"][0]
        faces = _accessor(gltf, binary, prim["indices"]).reshape(-1, 3).astype(np.int32)
        base = _accessor(gltf, binary, prim["attributes"]["POSITION"]).astype(np.float64)
        targets = [_accessor(gltf, binary, t["POSITION"]) for t in prim.get("targets", [])]
        if not targets:
            frames.append(base)
            continue
        sampler = weights_of[c]
        w = _accessor(gltf, binary, sampler["output"]).reshape(-1, len(targets))
        skip = 1 if frames else 0  # the chunk's first key repeats the previous chunk's last frame
        for k in range(skip, len(w)):
            frames.append(base + np.tensordot(w[k], np.stack(targets), axes=1))
    return np.asarray(frames, np.float32), faces, fps
