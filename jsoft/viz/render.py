"""A small headless software renderer for meshes (NumPy only; PIL writes the PNGs).

    img = render(vertices, faces, colors=None, view="front", size=(512, 512))   # uint8 (H, W, 3)
    save_png("body.png", tile([img_a, img_b], labels=["mean", "beta1 = -2"]))

Orthographic camera on a circle around the Y (up) axis, z-buffered triangles, smooth (per-vertex
normal) Lambert shading with two-sided lighting, optional per-vertex colours (see `colormap`). The
scene is given in metres, Y up, +Z forward (the body convention); the camera frames the mesh's bounding
box unless `bounds` is given, so several renders can share one scale.
Every face is rasterised in one vectorised pass: a 7k-face mesh at 512 x 512 takes tens of ms.
"""
from __future__ import annotations

import io
import os
from collections.abc import Callable

import numpy as np

from jsoft.files import write_bytes

# Camera yaw in degrees about +Y; 0 looks at the front (+Z) of a body, 90 at its left side (+X).
VIEWS = {"front": 0.0, "left": 90.0, "back": 180.0, "right": -90.0, "side": -90.0}
DEFAULT_COLOR = (0.72, 0.74, 0.80)  # light clay, so shading reads well on white
_CHUNK = 1 << 21  # candidate pixels per rasterisation pass (~100 MB of temporaries)
_LIGHT = np.array([-0.35, 0.55, 1.0]) / np.linalg.norm([-0.35, 0.55, 1.0])  # camera frame, upper left


def view_rotation(view) -> np.ndarray:
    """World -> camera rotation (3, 3) for a view name, a yaw in degrees, or a (yaw, pitch) pair.

    Camera frame: x to the image right, y up, z toward the viewer. Positive pitch looks from above.
    """
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; use one of {sorted(VIEWS)} or a yaw angle in degrees")
        yaw, pitch = VIEWS[view], 0.0
    elif np.ndim(view) == 0:
        yaw, pitch = float(view), 0.0
    else:
        yaw, pitch = (float(a) for a in view)
    y, p = np.radians(-yaw), np.radians(pitch)
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return rx @ ry


def bounds_of(*vertex_sets) -> np.ndarray:
    """Common bounding box (2, 3) of several (..., V, 3) arrays: pass it as `bounds` to frame them alike."""
    pts = np.concatenate([np.asarray(v, np.float64).reshape(-1, 3) for v in vertex_sets])
    return np.stack([pts.min(0), pts.max(0)])


def _vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render(vertices, faces, colors=None, view="front", size=(512, 512), *, bounds=None,
           background=(1.0, 1.0, 1.0), margin: float = 0.05) -> np.ndarray:
    """Render a triangle mesh to an RGB image.

    vertices (V, 3) metres; faces (F, 3) int; colors (V, 3) in [0, 1] or None (clay grey);
    view: "front" | "back" | "left" | "right" | "side" (= right), a yaw in degrees, or (yaw, pitch);
    size (W, H) pixels; bounds (2, 3) world box to frame (default: the mesh's own); margin: fraction
    of the image left free on each side. Returns uint8 (H, W, 3).
    """
    w_px, h_px = int(size[0]), int(size[1])
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    rot = view_rotation(view)
    cam = v @ rot.T
    box = bounds_of(v) if bounds is None else np.asarray(bounds, np.float64)
    corners = np.stack(np.meshgrid(*box.T, indexing="ij"), -1).reshape(-1, 3) @ rot.T
    lo, hi = corners.min(0), corners.max(0)
    extent = np.maximum(hi - lo, 1e-9)
    scale = min(w_px * (1 - 2 * margin) / extent[0], h_px * (1 - 2 * margin) / extent[1])
    center = 0.5 * (lo + hi)
    sx = (cam[:, 0] - center[0]) * scale + 0.5 * w_px  # pixel columns, centres at j + 0.5
    sy = 0.5 * h_px - (cam[:, 1] - center[1]) * scale  # pixel rows grow downwards
    depth = cam[:, 2]

    bg = np.asarray(background, np.float64)
    image = np.broadcast_to(bg, (h_px, w_px, 3)).copy()
    if len(f) == 0:
        return _to_uint8(image)
    x0, x1, x2 = sx[f[:, 0]], sx[f[:, 1]], sx[f[:, 2]]
    y0, y1, y2 = sy[f[:, 0]], sy[f[:, 1]], sy[f[:, 2]]
    det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok = np.abs(det) > 1e-12
    # Pixel-centre bounding box of each face, clipped to the image.
    cx0 = np.clip(np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5), 0, w_px).astype(np.int64)
    cx1 = np.clip(np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5), -1, w_px - 1).astype(np.int64)
    cy0 = np.clip(np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5), 0, h_px).astype(np.int64)
    cy1 = np.clip(np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5), -1, h_px - 1).astype(np.int64)
    bw = np.where(ok, np.maximum(cx1 - cx0 + 1, 0), 0)
    bh = np.where(ok, np.maximum(cy1 - cy0 + 1, 0), 0)
    count = bw * bh
    # Z-buffer over the whole image: nearest fragment (largest camera z) per pixel.
    zbuf = np.full(h_px * w_px, -np.inf)
    fbuf = np.full(h_px * w_px, -1, np.int64)
    bbuf = np.zeros((h_px * w_px, 3))
    # Candidate pixels are generated per chunk of faces so memory stays bounded when faces are large.
    cum = np.cumsum(count)
    cuts = np.searchsorted(cum, np.arange(_CHUNK, cum[-1], _CHUNK)) if cum[-1] > 0 else []
    for lo_f, hi_f in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(f)]])):
        ids = np.arange(lo_f, hi_f)
        fid = np.repeat(ids, count[ids])
        if len(fid) == 0:
            continue
        local = np.arange(len(fid)) - np.repeat(np.cumsum(count[ids]) - count[ids], count[ids])
        px = cx0[fid] + local % bw[fid]
        py = cy0[fid] + local // bw[fid]
        # Barycentric coordinates of the pixel centres (edge functions of the screen triangle).
        qx, qy = px + 0.5 - x0[fid], py + 0.5 - y0[fid]
        d = det[fid]
        l1 = ((y2 - y0)[fid] * qx - (x2 - x0)[fid] * qy) / d
        l2 = (-(y1 - y0)[fid] * qx + (x1 - x0)[fid] * qy) / d
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        fid, px, py, l0, l1, l2 = fid[inside], px[inside], py[inside], l0[inside], l1[inside], l2[inside]
        z = l0 * depth[f[fid, 0]] + l1 * depth[f[fid, 1]] + l2 * depth[f[fid, 2]]
        pix = py * w_px + px
        order = np.lexsort((-z, pix))
        pix_sorted = pix[order]
        first = order[np.concatenate([[True], pix_sorted[1:] != pix_sorted[:-1]])] if len(order) else order
        win = first[z[first] > zbuf[pix[first]]]
        zbuf[pix[win]] = z[win]
        fbuf[pix[win]] = fid[win]
        bbuf[pix[win]] = np.stack([l0[win], l1[win], l2[win]], 1)
    pix = np.flatnonzero(fbuf >= 0)
    fid, bc = fbuf[pix], bbuf[pix]

    tri = f[fid]
    normal = np.einsum("pk,pkc->pc", bc, _vertex_normals(cam, f)[tri])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    normal *= np.where(normal[:, 2:] < 0, -1.0, 1.0)  # two-sided: light the inside of open meshes too
    shade = 0.25 + 0.75 * np.clip(normal @ _LIGHT, 0.0, 1.0)
    if colors is None:
        base = np.broadcast_to(np.asarray(DEFAULT_COLOR), (len(fid), 3))
    else:
        base = np.einsum("pk,pkc->pc", bc, np.asarray(colors, np.float64)[tri])
    image.reshape(-1, 3)[pix] = base * shade[:, None]
    return _to_uint8(image)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colormap(values, vmin=None, vmax=None, cmap: str = "viridis") -> np.ndarray:
    """Per-vertex scalars (V,) -> colours (V, 3) in [0, 1] with a matplotlib colour map.

    vmin / vmax default to the data range; values outside are clipped.
    """
    from matplotlib import colormaps

    x = np.asarray(values, np.float64)
    lo = np.nanmin(x) if vmin is None else vmin
    hi = np.nanmax(x) if vmax is None else vmax
    t = np.clip((x - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return colormaps[cmap](t)[..., :3]


def tile(images, labels=None, cols: int | None = None, pad: int = 6, background: int = 255,
         font_size: int = 14, title: str | None = None) -> np.ndarray:
    """Arrange uint8 (H, W, 3) images in a grid (row-major), each with an optional label above it.

    Images may differ in size; cols defaults to one row. Returns uint8 (H, W, 3).
    """
    from PIL import Image, ImageDraw, ImageFont

    images = [np.asarray(im, np.uint8) for im in images]
    if not images:
        raise ValueError("tile needs at least one image")
    cols = len(images) if cols is None else max(1, int(cols))
    rows = -(-len(images) // cols)
    # Each column is as wide as its widest image, each row as tall as its tallest.
    col_w = [max(im.shape[1] for im in images[c::cols]) for c in range(cols)]
    row_h = [max(im.shape[0] for im in images[r * cols:(r + 1) * cols]) for r in range(rows)]
    label_h = font_size + 6 if labels else 0
    title_h = font_size + 12 if title else 0
    xs = np.concatenate([[0], np.cumsum(np.asarray(col_w) + pad)]) + pad
    ys = np.concatenate([[0], np.cumsum(np.asarray(row_h) + label_h + pad)]) + pad + title_h
    canvas = Image.new("RGB", (int(xs[-1]), int(ys[-1])), (background,) * 3)
    draw = ImageDraw.Draw(canvas)
    try:
        font = ImageFont.load_default(size=font_size)
    except TypeError:  # Pillow < 10.1 has one fixed-size default font
        font = ImageFont.load_default()
    if title:
        draw.text((pad, pad), title, fill=(0, 0, 0), font=font)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        x, y = int(xs[c]), int(ys[r])
        if labels and i < len(labels) and labels[i]:
            draw.text((x + 2, y), str(labels[i]), fill=(0, 0, 0), font=font)
        canvas.paste(Image.fromarray(im), (x + (col_w[c] - im.shape[1]) // 2, y + label_h))
    return np.asarray(canvas)


def save_png(path, image) -> None:
    """Write a uint8 (H, W, 3) image as PNG, creating folders as needed."""
    from PIL import Image

    path = os.fspath(path)
    folder = os.path.dirname(path)
    if folder:
        os.makedirs(folder, exist_ok=True)
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG", optimize=True)
    write_bytes(path, buf.getvalue())  # atomic: a killed run never leaves a torn PNG


def save_figure(path, fig, **kwargs) -> None:
    """Write a matplotlib figure atomically (PNG unless kwargs say otherwise)."""
    buf = io.BytesIO()
    fig.savefig(buf, format=kwargs.pop("format", "png"), **kwargs)
    write_bytes(path, buf.getvalue())


def save_gif(path, frames, fps: float, progress: Callable[[int], None] | None = None) -> None:
    """Write uint8 (H, W, 3) frames as a looping GIF at fps, atomically; progress(n) as frame n goes to
    the encoder (Pillow converts the frames one by one as it takes them: the slow part of a long GIF)."""
    from PIL import Image

    def images():
        for n, f in enumerate(frames, 1):
            if progress is not None:
                progress(n)
            yield Image.fromarray(np.asarray(f, np.uint8))

    stream = images()
    buf = io.BytesIO()
    next(stream).save(buf, format="GIF", save_all=True, append_images=stream, duration=int(round(1000 / fps)), loop=0)
    write_bytes(path, buf.getvalue())
