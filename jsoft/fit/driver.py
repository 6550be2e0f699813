"""The sequence fit: shape, poses frame by frame, offsets (Eq. 3), checks and retries; many sequences on many devices.

    res = fit_sequence(body, meshes)            # meshes (T, V, 3) metres, any placement and heading
    res.beta, res.theta, res.trans, res.offsets, res.residual_mm, res.status, res.flagged
    results = fit_sequences(body, [meshes_a, load_b], devices=jax.devices())

The steps of `fit_sequence` are listed in `jsoft.fit`; the solves are in `jsoft.fit.solve`.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import lbs
from jsoft.body.model import Body
from jsoft.body.rotations import matrix_to_aa
from jsoft.chunks import chunked_map, pad_rows
from jsoft.errors import InputError, NumericalError
from jsoft.fit.rig import Rig, make_rig, select_vertices
from jsoft.fit.solve import (
    CONVERGED,
    FAILED,
    kabsch_starts,
    solve_beta,
    solve_poses,
    solve_poses_scan,
    solve_shape,
)


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Knobs of `fit_sequence` (the `fit` section of a run config has the same keys).

    pose_vertices     how many vertices enter the pose solve (stratified by dominant joint); 0 = all
    shape_frames      how many frames (evenly spread over the sequence, first included) fix beta: the
                      first frame with its pose (the paper), then shape_rounds rounds of poses of all
                      shape frames / beta over all of them (shape_rounds)
    strategy          "scan": each frame warm-started from the last solutions (lax.scan; the default);
                      "kabsch": each frame from its own closed-form start (frames independent);
                      "chunk": frames vmapped in chunks, each started from the previous chunk's last frame
    chunk             frames per compiled call (and per progress update)
    max_steps         LM steps per frame (pose); shape_max_steps for the shape solve
    atol, rtol        LM termination: every residual must change by less than atol + rtol |r| micrometres
                      and every unknown by less than atol mrad / mm in the last accepted step
    weight_tol        skinning weights below this are dropped in the solve only (sparse gathers); the
                      reported residual and offsets always use the exact weights
    pose_prior        weight (um per mrad) of a pull of every joint toward its start (the previous frame in
                      "scan"): temporal smoothing, biased toward the start; measured no help against soft
                      tissue on simulated data (it drags the joints the tissue moves), so 0 = off
    extrapolate       "scan": start each frame from the previous one moved on by this fraction of the last
                      frame-to-frame change (constant-velocity guess; 0 = the previous frame as it is)
    flag_factor       a frame is suspect when its residual exceeds flag_factor x the sequence median ...
    flag_floor_mm     ... and the median by at least this much (noise-free fits have tiny medians)
    retry             retry suspect frames from other starts before flagging them
    """

    pose_vertices: int = 512
    shape_frames: int = 1
    strategy: str = "scan"
    chunk: int = 64
    max_steps: int = 30
    shape_max_steps: int = 100
    atol: float = 1.0
    rtol: float = 1e-2
    weight_tol: float = 1e-5
    shape_rounds: int = 2
    pose_prior: float = 0.0
    extrapolate: float = 1.0
    flag_factor: float = 5.0
    flag_floor_mm: float = 5.0
    retry: bool = True

    def __post_init__(self):
        if self.strategy not in ("scan", "kabsch", "chunk"):
            raise ValueError(f"unknown fit strategy {self.strategy!r} (expected scan, kabsch or chunk)")
        if self.chunk < 1 or self.max_steps < 2 or self.shape_max_steps < 2 or self.shape_frames < 1 or self.shape_rounds < 0:
            raise ValueError("fit options: chunk >= 1, max_steps >= 2, shape_max_steps >= 2, shape_frames >= 1, "
                             "shape_rounds >= 0 expected")
        if self.atol <= 0 or self.rtol < 0 or self.pose_prior < 0 or self.flag_factor < 1 or self.flag_floor_mm < 0:
            raise ValueError("fit options: atol > 0, rtol >= 0, pose_prior >= 0, flag_factor >= 1, flag_floor_mm >= 0 expected")
        if self.pose_vertices < 0:
            raise ValueError(f"fit options: pose_vertices >= 0 expected (0 = all), got {self.pose_vertices}")


_ARRAYS = ("beta", "theta", "trans", "offsets", "residual_mm", "status", "steps", "retried", "flagged")


@dataclasses.dataclass
class FitResult:
    """What `fit_sequence` found for one sequence of T frames (NumPy arrays).

    beta (B,), theta (T, K, 3) axis-angle local rotations, trans (T, 3) metres, offsets (T, V, 3) metres
    (rest-space Delta of Eq. 3; zeros on frames whose mesh is not finite), residual_mm (T,) mean vertex
    distance |S - M(beta, theta)| in mm (NaN where the mesh is not finite), status (T,) int32 per frame
    (CONVERGED 0; MAX_STEPS 1: LM stopped at max_steps, accepted when the residual is normal; FAILED 2),
    steps (T,) int LM steps (retries included), retried (T,) bool, flagged (T,) bool (still failing after
    the retries, or no finite mesh: do not train on these frames), shape_steps, shape_status, timing
    (seconds) and the options used.
    """

    beta: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    offsets: np.ndarray
    residual_mm: np.ndarray
    status: np.ndarray
    steps: np.ndarray
    retried: np.ndarray
    flagged: np.ndarray
    shape_steps: int
    shape_status: int
    timing: dict
    options: FitOptions

    @property
    def failed_frames(self) -> int:
        return int(self.flagged.sum())

    @property
    def converged(self) -> np.ndarray:
        return self.status == CONVERGED

    def arrays(self) -> dict:
        """The per-sequence arrays as a flat dict (what the fit stage stores)."""
        return {k: getattr(self, k) for k in _ARRAYS}

    @classmethod
    def from_arrays(cls, stored: dict, options: FitOptions) -> FitResult:
        """The result back from `arrays()` (plus shape_steps / shape_status when stored); the per-frame
        diagnostics a file may lack get neutral values (NaN residual, status 0, no steps, not retried)."""
        n = len(stored["theta"])
        get = stored.get
        return cls(
            beta=stored["beta"], theta=stored["theta"], trans=stored["trans"], offsets=stored["offsets"],
            residual_mm=get("residual_mm", np.full(n, np.nan, np.float32)),
            status=get("status", np.zeros(n, np.int32)).astype(np.int32), steps=get("steps", np.zeros(n, np.int32)),
            retried=get("retried", np.zeros(n, bool)).astype(bool), flagged=stored["flagged"].astype(bool),
            shape_steps=int(get("shape_steps", 0)), shape_status=int(get("shape_status", 0)), timing={},
            options=options)


def check_meshes(body: Body, meshes, name: str | None = None) -> np.ndarray:
    """meshes (T, V, 3) or (V, 3) as float32 (T, V, 3); InputError when they do not fit the body."""
    m = np.asarray(meshes, dtype=np.float32)
    if m.ndim == 2:
        m = m[None]
    if m.ndim != 3 or m.shape[-1] != 3:
        raise InputError(name, f"meshes have shape {m.shape}", "(frames, vertices, 3)")
    if m.shape[1] != body.num_vertices:
        raise InputError(name, f"meshes have {m.shape[1]} vertices but the body has {body.num_vertices}",
                         "registered meshes with the body's topology")
    if m.shape[0] == 0:
        raise InputError(name, "no frames")
    return m


@jax.jit
def frame_outputs(body: Body, beta, theta, trans, meshes):
    """Full-mesh residual and offsets: theta (F, K, 3), trans (F, 3), meshes (F, V, 3) m
    -> (residual_mm (F,) mean vertex distance, offsets (F, V, 3) Eq. 3)."""
    posed = lbs.skin(body, beta, theta, trans)
    res = jnp.mean(jnp.linalg.norm(posed - meshes, axis=-1), -1) * 1e3
    return res, lbs.offsets_from_mesh(body, beta, theta, trans, meshes)


def _outputs(body, beta, theta, trans, meshes, chunk):
    """Full-mesh residual (T,) and offsets (T, V, 3) (writable NumPy), `chunk` frames per compiled call."""
    return chunked_map(lambda th, tr, m: frame_outputs(body, beta, th, tr, m), theta, trans, meshes, chunk=chunk)


# ---------------------------------------------------------------------------------------------------
# The sequence fit


def fit_sequence(body: Body, meshes, *, beta=None, options: FitOptions | None = None,
                 progress: Callable[[int], None] | None = None, name: str | None = None,
                 vertex_weights: np.ndarray | None = None, rig: Rig | None = None,
                 vertices: np.ndarray | None = None) -> FitResult:
    """Fit beta, theta and trans to registered meshes (T, V, 3) (metres; any placement and heading) and
    extract the rest-space soft-tissue offsets (Eq. 3).

    beta: give it to keep the shape fixed (only poses are fitted). progress(n) is called with the number
    of frames just finished. name labels errors (e.g. the sequence's file and key). vertex_weights (V,):
    weights of the vertices' residuals in the solves (e.g. `soft_weights`; default 1, plain Eq. 4).
    rig/vertices: a prepared `make_rig` (reuse it across sequences of one body) and its vertex ids.
    """
    opt = options or FitOptions()
    meshes = check_meshes(body, meshes, name)
    n_frames = meshes.shape[0]
    t_start = time.perf_counter()
    if rig is None:
        vertices = select_vertices(body, opt.pose_vertices)
        rig = make_rig(body, vertices, opt.weight_tol, vertex_weights)
    elif vertices is None:
        raise ValueError("fit_sequence: pass the vertex ids of a prepared rig")
    finite = np.isfinite(meshes).all(axis=(1, 2))
    if not finite.any():
        raise InputError(name, "no frame has finite vertex positions")
    targets = meshes[:, vertices]
    prior = jnp.float32(opt.pose_prior)

    # Shape (and pose) on the first frame(s) with finite meshes, evenly spread.
    good_ids = np.flatnonzero(finite)
    pick = good_ids[np.unique(np.linspace(0, len(good_ids) - 1, min(opt.shape_frames, len(good_ids))).round().astype(int))]
    beta_fit, rot_s, trans_s, shape_status, shape_steps = _fit_shape(rig, beta, targets[pick], prior, opt)
    if not np.all(np.isfinite(np.asarray(beta_fit))):
        raise NumericalError(f"{name or 'fit'}: the shape solve returned a non-finite beta (frames {pick.tolist()})")
    t_shape = time.perf_counter()

    chunk = min(opt.chunk, n_frames)
    frames = _fit_poses(rig, beta_fit, targets, finite, (rot_s[0], trans_s[0]), targets[pick[0]], prior, opt,
                        chunk, progress)
    t_pose = time.perf_counter()

    frames.theta = np.array(matrix_to_aa(jnp.asarray(frames.rot)))
    frames.residual, frames.offsets = _outputs(body, beta_fit, frames.theta, frames.trans, meshes, chunk)
    retried = np.zeros(n_frames, bool)
    suspect = _suspects(frames.residual, frames.status, finite, opt)
    if opt.retry and suspect.any():
        retried = suspect.copy()
        _retry(body, rig, beta_fit, meshes, targets, np.flatnonzero(suspect), frames, prior, opt)
        suspect = _suspects(frames.residual, frames.status, finite, opt)
    # Frames with no usable mesh: the pose of the nearest good frame, zero offsets, NaN residual, flagged.
    theta, trans = _fill_missing(frames.theta, frames.trans, finite)
    frames.offsets[~finite] = 0.0
    frames.residual[~finite] = np.nan
    t_end = time.perf_counter()
    return FitResult(
        beta=np.asarray(beta_fit), theta=theta.astype(np.float32), trans=trans.astype(np.float32),
        offsets=frames.offsets.astype(np.float32), residual_mm=frames.residual.astype(np.float32),
        status=frames.status, steps=frames.steps, retried=retried, flagged=suspect | ~finite,
        shape_steps=shape_steps, shape_status=shape_status,
        timing={"shape_s": t_shape - t_start, "pose_s": t_pose - t_shape, "check_s": t_end - t_pose,
                "total_s": t_end - t_start},
        options=opt,
    )


def _fit_shape(rig: Rig, beta, targets, prior, opt: FitOptions):
    """Beta and the poses of the shape frames, targets (F, N, 3) -> (beta, rot (F, K, 3, 3), trans (F, 3),
    status, steps). A given beta is kept (the poses are then the closed-form starts)."""
    kw = {"atol": opt.atol, "rtol": opt.rtol}
    beta0 = jnp.zeros((rig.shapedirs.shape[-1],), jnp.float32) if beta is None else jnp.asarray(beta, jnp.float32)
    tgt = jnp.asarray(targets)
    rot, trans = kabsch_starts(rig, beta0, tgt)
    if beta is not None:
        return beta0, rot, trans, CONVERGED, 0
    # Beta and pose jointly on the first frame (the paper's choice) ...
    beta_fit, r1, t1, st, n = solve_shape(rig, rot[:1], trans[:1], tgt[:1], max_steps=opt.shape_max_steps, **kw)
    status, steps = int(st), int(n)
    rot, trans = rot.at[0].set(r1[0]), trans.at[0].set(t1[0])
    # ... then, with several shape frames, alternate poses of all of them and beta over all of them:
    # soft tissue frozen into any one frame then averages out of beta.
    for _ in range(opt.shape_rounds if len(targets) > 1 else 0):
        rot, trans, _, _ = solve_poses(rig, beta_fit, rot, trans, tgt, prior, max_steps=opt.max_steps, **kw)
        beta_fit, st, n = solve_beta(rig, beta_fit, rot, trans, tgt, max_steps=opt.shape_max_steps, **kw)
        status, steps = max(status, int(st)), steps + int(n)
    return beta_fit, rot, trans, status, steps


@dataclasses.dataclass
class _Frames:
    """The per-frame solution of a sequence while it is fitted (NumPy); retries replace frames in place.

    rot (T, K, 3, 3) local rotations, trans (T, 3), status (T,) int32, steps (T,) int32; after the pose
    pass also theta (T, K, 3), residual (T,) mm and offsets (T, V, 3).
    """

    rot: np.ndarray
    trans: np.ndarray
    status: np.ndarray
    steps: np.ndarray
    theta: np.ndarray | None = None
    residual: np.ndarray | None = None
    offsets: np.ndarray | None = None

    def keep_better(self, ids, rot, theta, trans, residual, offsets, status) -> None:
        """Take the candidates for frames `ids` whose residual is finite and lower than the current one
        (or where the current one is not finite)."""
        better = np.isfinite(residual) & (~np.isfinite(self.residual[ids]) | (residual < self.residual[ids]))
        f = ids[better]
        self.rot[f], self.theta[f], self.trans[f] = rot[better], theta[better], trans[better]
        self.residual[f], self.offsets[f], self.status[f] = residual[better], offsets[better], status[better]


def _fit_poses(rig: Rig, beta, targets, finite, start, fallback, prior, opt: FitOptions, chunk: int,
               progress) -> _Frames:
    """The pose of every frame with beta fixed, `chunk` frames per compiled call, by `opt.strategy`.

    targets (T, N, 3), finite (T,) bool, start (rot, trans) of the first shape frame, fallback (N, 3) the
    target that stands in for a missing mesh in the closed-form starts ("kabsch").
    """
    n_frames, k = targets.shape[0], rig.j_template.shape[0]
    kw = {"max_steps": opt.max_steps, "atol": opt.atol, "rtol": opt.rtol}
    frames = _Frames(rot=np.zeros((n_frames, k, 3, 3), np.float32), trans=np.zeros((n_frames, 3), np.float32),
                     status=np.full(n_frames, FAILED, np.int32), steps=np.zeros(n_frames, np.int32))
    start = start * 2  # the last two good solutions, latest first
    for a in range(0, n_frames, chunk):
        b = min(n_frames, a + chunk)
        tgt = jnp.asarray(pad_rows(targets[a:b], chunk))
        ok = jnp.asarray(pad_rows(finite[a:b], chunk))
        if opt.strategy == "scan":
            out, start = solve_poses_scan(rig, beta, start, tgt, ok, prior, opt.extrapolate, **kw)
        else:
            if opt.strategy == "kabsch":
                r0, t0 = kabsch_starts(rig, beta, jnp.where(ok[:, None, None], tgt, fallback))
            else:  # "chunk": every frame of the chunk starts from the previous chunk's last good frame
                r0 = jnp.broadcast_to(start[0], (chunk,) + start[0].shape)
                t0 = jnp.broadcast_to(start[1], (chunk, 3))
            out = solve_poses(rig, beta, r0, t0, jnp.where(ok[:, None, None], tgt, 0.0), prior,
                              vectorize=opt.strategy == "chunk", **kw)
        r, t, st, n = (np.asarray(o)[: b - a] for o in out)
        frames.rot[a:b], frames.trans[a:b], frames.steps[a:b] = r, t, n
        frames.status[a:b] = np.where(finite[a:b], st, FAILED)
        if opt.strategy != "scan":
            good = np.flatnonzero(finite[a:b] & np.isfinite(r).all(axis=(1, 2, 3)) & np.isfinite(t).all(1))
            if len(good):
                start = (jnp.asarray(r[good[-1]]), jnp.asarray(t[good[-1]])) * 2
        if progress is not None:
            progress(b - a)
    return frames


def _suspects(residual, status, finite, opt: FitOptions) -> np.ndarray:
    """Frames to distrust: the solve failed (not merely stopped at max_steps), the residual is not finite,
    or it is far above the sequence median."""
    ok = finite & np.isfinite(residual)
    med = float(np.median(residual[ok])) if ok.any() else 0.0
    far = residual > max(opt.flag_factor * med, med + opt.flag_floor_mm)
    return finite & ((status == FAILED) | ~np.isfinite(residual) | far)


def _retry(body, rig, beta, meshes, targets, ids, frames: _Frames, prior, opt: FitOptions, chunk: int = 8):
    """Re-solve frames `ids` from three other starts (their own closed-form start, the frame two back,
    the rest pose aligned by the root's Kabsch fit) and keep the best finite result in `frames`.
    Few frames fail, so the calls are small and run the frames one after another."""
    kw = {"max_steps": opt.max_steps, "atol": opt.atol, "rtol": opt.rtol}
    r_k, t_k = (np.asarray(x) for x in kabsch_starts(rig, beta, jnp.asarray(targets[ids])))
    back = np.maximum(ids - 2, 0)
    rest_rot = np.broadcast_to(np.eye(3, dtype=np.float32), r_k.shape).copy()
    rest_rot[:, 0] = r_k[:, 0]
    solve = lambda r0, t0, x: solve_poses(rig, beta, r0, t0, x, prior, **kw)
    for r0, t0 in [(r_k, t_k), (frames.rot[back], frames.trans[back]), (rest_rot, t_k)]:
        r, t, st, n = chunked_map(solve, r0, t0, targets[ids], chunk=chunk)
        th = np.asarray(matrix_to_aa(jnp.asarray(r)))
        res, off = _outputs(body, beta, th, t, meshes[ids], chunk)
        frames.steps[ids] += n
        frames.keep_better(ids, r, th, t, res, off, st)


def _fill_missing(theta, trans, finite):
    """Copy the nearest earlier (else later) good frame's pose into frames without a finite mesh."""
    theta, trans = theta.copy(), trans.copy()
    good = np.flatnonzero(finite)
    for f in np.flatnonzero(~finite):
        src = good[good < f][-1] if (good < f).any() else good[0]
        theta[f], trans[f] = theta[src], trans[src]
    return theta, trans


# ---------------------------------------------------------------------------------------------------
# Several sequences, several devices


def fit_sequences(body: Body, sequences, *, devices=None, rig: Rig | None = None,
                  vertices: np.ndarray | None = None, options: FitOptions | None = None,
                  names: list[str] | None = None, on_done: Callable[[int, FitResult, float], None] | None = None,
                  progress: Callable[[int], None] | None = None) -> list[FitResult]:
    """`fit_sequence` of each of several sequences, spread over `devices` (a list, or a Mesh).

    sequences: meshes (T_i, V, 3), or functions returning them (read when a device takes the sequence).
    Sequence i is fitted on device i % n by one host thread per device (`jsoft.distributed.map_on_devices`),
    with the body and rig copied to each device once: the same program on the same kind of device, so the
    results equal a one-device fit, and the devices run at once. on_done(i, result, seconds) is called as
    each one finishes (from its worker thread; e.g. to write it). devices=None: one after another.
    """
    from jsoft import distributed

    opt = options or FitOptions()
    if rig is None:
        vertices = select_vertices(body, opt.pose_vertices)
        rig = make_rig(body, vertices, opt.weight_tol)
    devs = distributed.local_devices(devices) if hasattr(devices, "devices") else list(devices or [])
    on = {d: (jax.device_put(body, d), jax.device_put(rig, d)) for d in devs}

    def one(i, dev):
        seq = sequences[i]
        meshes = seq() if callable(seq) else seq
        b, r = on[dev] if dev is not None else (body, rig)
        t0 = time.perf_counter()
        res = fit_sequence(b, meshes, options=opt, rig=r, vertices=vertices, progress=progress,
                           name=names[i] if names else None)
        if on_done is not None:
            on_done(i, res, time.perf_counter() - t0)
        return res

    if not devs:
        return [one(i, None) for i in range(len(sequences))]
    return distributed.map_on_devices(one, list(range(len(sequences))), devs)
