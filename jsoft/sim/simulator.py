"""The soft-tissue simulator: a skinned-frame nonlinear tethered membrane on the body surface.

Every soft vertex i carries a world-frame displacement u_i from its skinned position x^_i = A_i v_i + b_i
(LBS of the rest vertex v_i); the simulated surface is x_i = x^_i + u_i, and the rest-space ground truth
is Delta_i = A_i^-1 u_i, so LBS(v + Delta) = x exactly (LBS is affine in the rest vertex). Per unit mass,
in the world frame (the design and its measurements: docs/measurements/sim.md):

    u'' = a_in                                              inertial forcing, a_in = -x^'' (smoothed)
          - w^2 (1 + |u|^2 / d^2) (P_n + g_t P_t) u         hardening tether, anisotropic in the CURRENT
                                                            skinned normal n (P_n = n n^T, P_t = I - P_n)
          - 2 zeta w u'                                     tether damping (implicit)
          + w^2 l^2 (Lap u)                                 membrane coupling (edge-length-weighted)
          - c_c (u' - mean of the neighbours' u')           neighbour-relative damping (implicit in u')
          [+ g - A_i g]                                     optional gravity about the rest-pose sag

integrated by symplectic Euler with S substeps per 60 fps frame, h = 1 / (60 S); the forcing is
interpolated linearly across the substeps. After each substep the position is projected onto the
constraints and the velocity follows the projection (v <- v + (u_proj - u) / h):
  inner-body contact u.n >= -c (tissue cannot pass through the muscle / bone underneath);
  strain limit |u| <= u_max (a safety net), scaled down where A_i is close to singular (det A_i small,
  near a sharply bent joint) so that Delta = A_i^-1 u stays bounded;
  kinematic vertices (stiff regions) keep u = 0.

Layout and cost: everything inside the scan (`jsoft.sim.core`) is vertex-major with the batch of
sequences LAST, u (V, 3, N), so that the neighbour gathers move contiguous rows of 3N floats (much faster
on CPU than gathering (N, V, 3) or scattering); neighbour sums use a padded fixed-degree table.
Per-shape arrays are jit ARGUMENTS (one compile for every shape), sequence lengths are cut into fixed
chunks and batches are padded to a fixed size, so a whole dataset compiles once. Units: metres,
seconds, radians.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from jsoft.body import hostmath
from jsoft.body.geometry import neighbours
from jsoft.body.lbs import has_pose_correctives
from jsoft.body.regions import Regions, paint, population_stats
from jsoft.distributed import is_sharded
from jsoft.errors import InputError, NumericalError
from jsoft.sim.core import (
    BodyArrays,
    Shape,
    initial_state,
    initial_state_sharded,
    run_chunk,
    run_chunk_sharded,
    seq_spec,
)
from jsoft.sim.tissue import TissueParams, tissue


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulator settings (hashable: changing one recompiles).

    substeps: S per frame (h = 1 / (fps S)); `choose_substeps` picks one from the stiffest vertex.
    fps: frame rate of the input motion and of the output, Hz.
    tangential_ratio: g_t, tangential / normal tether stiffness (lower values mix normal and tangential
      modes around thin limbs and raise their damping above the design; docs/measurements/sim.md).
    coupling_length: l, membrane coupling length, m; capped per vertex at coupling_cap x its mean edge
      length so that a fine mesh (face, hands) does not make the coupling arbitrarily stiff.
    neighbour_damping: c_c, 1/s.
    hardening, anisotropy, contact, strain_limit: the nonlinear terms (all on by default).
    gravity: add g - A_i g (off by default: the rest pose already holds its sag; an ablation).
    smooth_hz: (pass, stop) edges of the zero-phase low-pass applied to the joint trajectories before they
      are differentiated twice, Hz (raised-cosine transition between them).
    burn_in: lead-in frames simulated before the sequence and dropped (they absorb the start-up
      transient). They are the motion's point reflection about its first frame (x(-k) = 2 x(0) - x(k),
      R(-k) = R(0) R(k)^T R(0)): position and velocity are continuous at frame 0, so the tissue enters
      the sequence already moving with it and no input frame is lost.
    chunk: frames per compiled scan call (the last chunk is padded; one compile for every length).
    max_speed: |u'| above this (m/s), or any non-finite value, is a blow-up.
    det_floor, det_full: the strain limit is scaled by clip((det A - det_floor) / (det_full - det_floor), 0, 1).
    """

    substeps: int = 6
    fps: float = 60.0
    tangential_ratio: float = 0.7
    coupling_length: float = 0.04
    coupling_cap: float = 0.3
    neighbour_damping: float = 6.0
    hardening: bool = True
    anisotropy: bool = True
    contact: bool = True
    strain_limit: bool = True
    gravity: bool = False
    hardening_onset: float = 0.5  # d = 0.5 h
    contact_depth: float = 0.4  # c = 0.4 h
    strain_max: float = 1.5  # u_max = 1.5 h
    smooth_hz: tuple = (8.0, 12.0)
    burn_in: int = 30
    chunk: int = 60
    max_speed: float = 30.0
    det_floor: float = 0.15
    det_full: float = 0.4

    def replace(self, **kw) -> SimConfig:
        return dataclasses.replace(self, **kw)


def make_body_arrays(body) -> BodyArrays:
    """The body's skinning weights, neighbour table and Laplacian weights (template edge lengths), host-side
    NumPy -> jnp."""
    v = np.asarray(body.template, np.float64)
    idx, mask = neighbours(body.faces, len(v))
    e = np.linalg.norm(v[idx] - v[:, None, :], axis=-1)
    inv_e2 = np.where(mask, 1.0 / np.maximum(e, 1e-6) ** 2, 0.0)
    edge_len = np.where(mask, e, 0.0).sum(1) / np.maximum(mask.sum(1), 1)
    pd = np.asarray(body.posedirs, np.float32) if has_pose_correctives(body) else np.zeros((len(v), 3, 0), np.float32)
    return BodyArrays(jnp.asarray(body.weights, jnp.float32), jnp.asarray(idx), jnp.asarray(mask, jnp.float32),
                      jnp.asarray(inv_e2, jnp.float32), jnp.asarray(edge_len, jnp.float32), jnp.asarray(pd))


def shape_arrays(body, beta, params: TissueParams, body_arrays: BodyArrays, config: SimConfig) -> Shape:
    """Per-shape arrays from tissue parameters (NumPy float32, ready to stack)."""
    rest = hostmath.shaped(body, beta)
    normals = hostmath.vertex_normals(rest, body.faces)
    f = np.asarray(params.freq, np.float64)
    h = np.asarray(params.thickness, np.float64)
    soft = np.asarray(params.soft, np.float64) * (h > 0)
    omega = 2 * np.pi * f
    d = np.maximum(config.hardening_onset * h, 1e-6)
    l_eff = np.minimum(config.coupling_length, config.coupling_cap * np.asarray(body_arrays.edge_len, np.float64))
    nb_soft = soft[np.asarray(body_arrays.nb)] * np.asarray(body_arrays.real)  # (V, D) real neighbours that are soft
    deg = np.maximum(nb_soft.sum(1, keepdims=True), 1.0)
    # Edge-length-weighted Laplacian, (Lap u)_i = (4 / D_i) sum_j (u_j - u_i) / |e_ij|^2 ~ the surface
    # Laplacian on a fairly regular mesh, whatever its resolution; over soft neighbours only.
    lap_w = 4.0 * np.asarray(body_arrays.inv_e2, np.float64) * nb_soft / deg
    avg_w = nb_soft / deg
    f32 = lambda a: np.asarray(a, np.float32)
    return Shape(
        rest=f32(rest), normals=f32(normals), omega=f32(omega), damping=f32(2 * np.asarray(params.zeta) * omega),
        inv_d2=f32(1.0 / d ** 2 if config.hardening else np.zeros_like(d)), contact=f32(config.contact_depth * h),
        umax=f32(config.strain_max * h), soft=f32(soft), coupling=f32(omega ** 2 * l_eff ** 2 * soft),
        lap_w=f32(lap_w), lap_sum=f32(lap_w.sum(1)), avg_w=f32(avg_w))


def stiffest_rate(shape: Shape, config: SimConfig) -> float:
    """An upper bound (rad/s) on the fastest mode: tether at full hardening plus the coupling's largest
    Laplacian eigenvalue (Gershgorin: twice the row sum of the weights)."""
    soft = np.asarray(shape.soft) > 0
    if not soft.any():
        return 0.0
    hard = 1.0 + (config.strain_max / config.hardening_onset) ** 2 if config.hardening else 1.0
    w2 = np.asarray(shape.omega, np.float64) ** 2 * hard + np.asarray(shape.coupling, np.float64) * 2 * np.asarray(shape.lap_sum)
    return float(np.sqrt(w2[soft].max()))


def choose_substeps(shapes: Sequence[Shape], config: SimConfig, courant: float = 1.2) -> int:
    """Smallest S with h * (fastest rate) <= courant for every shape (symplectic Euler needs < 2)."""
    rate = max(stiffest_rate(s, config) for s in shapes)
    return max(2, int(np.ceil(rate / (config.fps * courant))))


# ---------------------------------------------------------------------------------------------------
# Host-side motion preprocessing (float64 NumPy: the second differences must not lose digits)


def lowpass_zero_phase(x: np.ndarray, fps: float, band: tuple, pad: int = 32) -> np.ndarray:
    """Zero-phase low-pass along axis 0 by FFT: gain 1 below band[0] Hz, raised cosine to 0 at band[1].

    The signal is extended by odd reflection about its end frames (continuing the velocity, so a motion at
    constant velocity stays exactly linear), filtered, and cut back. Returns frames -2 .. T+1 of the
    filtered signal, (T + 4, ...): the callers need two frames of look-back and look-ahead.
    """
    x = np.asarray(x, np.float64)
    t = len(x)
    p = max(pad, 2)
    padded = np.pad(x, [(p, p)] + [(0, 0)] * (x.ndim - 1), mode="reflect", reflect_type="odd") if t > 1 else np.repeat(x, 2 * p + 1, 0)
    n = len(padded)
    # Remove the line through the two ends first: the FFT treats the signal as periodic, and a ramp's
    # wrap-around jump would ring through the whole sequence (a body walking away would "vibrate").
    ramp = np.linspace(0.0, 1.0, n).reshape((-1,) + (1,) * (x.ndim - 1))
    trend = padded[:1] + ramp * (padded[-1:] - padded[:1])
    padded = padded - trend
    f = np.fft.rfftfreq(n, 1.0 / fps)
    lo, hi = band
    gain = np.where(f <= lo, 1.0, np.where(f >= hi, 0.0, 0.5 * (1 + np.cos(np.pi * (f - lo) / max(hi - lo, 1e-9)))))
    y = np.fft.irfft(np.fft.rfft(padded, axis=0) * gain.reshape((-1,) + (1,) * (x.ndim - 1)), n=n, axis=0) + trend
    return y[p - 2: p + t + 2]


def _lead_in_frames(T: int, frames: int) -> np.ndarray:
    """The source frame k of lead-in frames -frames .. -1 of a T-frame clip (reflected back and forth
    when the clip is shorter than the lead-in)."""
    k = np.arange(frames, 0, -1)
    return (T - 1) - np.abs((k % (2 * (T - 1))) - (T - 1)) if T > 1 else np.zeros_like(k)


def lead_in_affines(g, t, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Prepend the point reflection of a motion about its first frame, joint by joint.

    g (T, K, 3, 3), t (T, K, 3) affine joint maps M_k = (g_k, t_k); frame -k is M_0 M_k^-1 M_0, i.e.
    (g0 gk^T g0, g0 gk^T (t0 - tk) + t0): positions and velocities continue smoothly through frame 0 (a
    translation at constant velocity stays exactly linear), so the burn-in enters the sequence already
    moving with it. Returns (frames + T, ...) arrays.
    """
    if frames <= 0:
        return g, t
    k = _lead_in_frames(len(g), frames)
    g0, t0 = g[0], t[0]
    gk_t = np.swapaxes(g[k], -1, -2)
    g_pre = np.einsum("kij,nkjl,klm->nkim", g0, gk_t, g0)
    t_pre = np.einsum("kij,nkjl,nkl->nki", g0, gk_t, t0[None] - t[k]) + t0
    return np.concatenate([g_pre, g]), np.concatenate([t_pre, t])


def lead_in(theta, trans, frames: int):
    """The point reflection of theta (T, K, 3), trans (T, 3) about frame 0 (`frames` frames put before it),
    as poses: rotations R0 Rk^T R0, translations 2 x0 - xk. For inspection; the simulator reflects the
    joint transforms directly (`lead_in_affines`)."""
    from jsoft.motion._batch import matrix_to_aa

    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    if frames <= 0:
        return theta, trans
    k = _lead_in_frames(len(theta), frames)
    r = hostmath.rodrigues(theta)
    pre = np.einsum("kij,nkjl,klm->nkim", r[0], np.swapaxes(r[k], -1, -2), r[0])
    return (np.concatenate([np.asarray(matrix_to_aa(pre), np.float32), theta]),
            np.concatenate([(2 * trans[0] - trans[k]).astype(np.float32), trans]))


class Motion(NamedTuple):
    """Per-frame joint inputs of one sequence (NumPy).

    G (T, K, 3, 3), t (T, K, 3): joint affine transforms x = G v + t (unsmoothed: output and normals);
    Ga (T + 1, K, 3, 3), ta (T + 1, K, 3): second time derivatives of the smoothed transforms at frames
    -1 .. T-1, 1/s^2 and m/s^2 (so that x^''_i = sum_j w_ij (Ga_j v_i + ta_j) exactly, linear in v_i);
    pose (T, P): pose-corrective feature (P = 0 without correctives).
    """

    G: np.ndarray
    t: np.ndarray
    Ga: np.ndarray
    ta: np.ndarray
    pose: np.ndarray


def motion_inputs(body, beta, theta, trans, config: SimConfig, burn_in: int = 0) -> Motion:
    """Joint transforms and their smoothed second differences for one sequence (theta (T, K, 3), trans (T, 3)),
    with `burn_in` lead-in frames prepended (`lead_in_affines`): the result has burn_in + T frames."""
    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    if theta.ndim != 3 or theta.shape[1:] != (body.num_joints, 3) or trans.shape != (len(theta), 3):
        raise InputError(None, f"motion of shape theta {theta.shape}, trans {trans.shape}",
                         f"theta (T, {body.num_joints}, 3) and trans (T, 3)")
    g, b = lead_in_affines(*hostmath.joint_affines(body, beta, theta, trans), burn_in)
    T, K = g.shape[:2]
    flat = np.concatenate([g.reshape(T, -1), b.reshape(T, -1)], 1)
    s = lowpass_zero_phase(flat, config.fps, config.smooth_hz)  # frames -2 .. T+1
    acc = (s[2:-1] - 2 * s[1:-2] + s[:-3]) * config.fps ** 2  # frames -1 .. T-1
    ga, ta = acc[:, :9 * K].reshape(-1, K, 3, 3), acc[:, 9 * K:].reshape(-1, K, 3)
    if has_pose_correctives(body):
        rot = hostmath.rodrigues(theta)
        pose = (rot[:, 1:] - np.eye(3)).reshape(len(theta), -1)
        pose = np.concatenate([np.repeat(pose[:1], burn_in, 0), pose])  # correctives of the first pose
    else:
        pose = np.zeros((T, 0))
    f32 = lambda a: np.asarray(a, np.float32)
    return Motion(f32(g), f32(b), f32(ga), f32(ta), f32(pose))


# ---------------------------------------------------------------------------------------------------
# Driving the core: batches of sequences, chunk by chunk


class Job(NamedTuple):
    """One sequence to simulate: a name (for messages), shape beta (B,), theta (T, K, 3), trans (T, 3),
    and its tissue parameters (None: painted from the body)."""

    name: str
    beta: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    params: TissueParams | None = None


class Chunk(NamedTuple):
    """Output frames [start, start + len) of job `job` (after the burn-in is dropped):
    vertices and offsets (c, V, 3) float32, metres."""

    job: int
    start: int
    vertices: np.ndarray
    offsets: np.ndarray


class Done(NamedTuple):
    """Job `job` is finished; stats: frames, strain / contact binding fractions of soft vertex-frames,
    peak |u| (m), substeps."""

    job: int
    stats: dict


class Simulator:
    """Simulates batches of sequences on one body with one compiled scan.

        sim = Simulator(body, SimConfig(), batch=8)
        for event in sim.stream(jobs): ...           # Chunk / Done events, memory bounded by one chunk
        result = sim.simulate_one(job)               # whole arrays, for tests and small runs

    regions: the body's painting (computed once when None) — used for default tissue parameters and to
    name the region in blow-up messages.
    devices: a `jax.sharding.Mesh` of this process's devices (`jsoft.distributed.local_mesh`): each batch
    of sequences is split over them (the batch is rounded up to a multiple of the device count with
    padding copies, as a short last batch already is). The numbers are those of one device.
    """

    def __init__(self, body, config: SimConfig = SimConfig(), batch: int = 8, regions: Regions | None = None,
                 devices=None):
        self.body = body
        self.config = config
        self.devices = devices if is_sharded(devices) else None
        n_dev = 1 if self.devices is None else self.devices.size
        self.batch = -(-int(batch) // n_dev) * n_dev
        self.body_arrays = make_body_arrays(body)
        self._replicated = None  # self.body_arrays on every device of `devices`, made on first use
        self._regions = regions
        self._stats = None

    @property
    def regions(self) -> Regions:
        if self._regions is None:
            self._regions = paint(self.body)
        return self._regions

    def tissue(self, beta) -> TissueParams:
        """Default per-vertex parameters of shape beta (painted regions, measured fatness)."""
        if self._stats is None:
            self._stats = population_stats(self.body)
        return tissue(self.body, beta, self.regions, stats=self._stats)[0]

    def shape(self, beta, params: TissueParams | None = None) -> Shape:
        params = self.tissue(beta) if params is None else params
        return shape_arrays(self.body, beta, params, self.body_arrays, self.config)

    def check_stability(self, shape: Shape, name: str = "") -> None:
        """Raise NumericalError when the configured substeps cannot be stable for this shape."""
        rate = stiffest_rate(shape, self.config)
        limit = 1.9 * self.config.fps * self.config.substeps
        if rate > limit:
            need = choose_substeps([shape], self.config)
            raise NumericalError(f"{name or 'sequence'}: substeps = {self.config.substeps} is unstable for its stiffest "
                                 f"vertex ({rate:.0f} rad/s > {limit:.0f}); use substeps >= {need}")

    def stream(self, jobs: Sequence[Job], check: bool = True) -> Iterator[Chunk | Done]:
        """Simulate `jobs` in batches (sorted by length so a batch wastes little padding)."""
        order = sorted(range(len(jobs)), key=lambda i: -len(jobs[i].theta))
        for start in range(0, len(order), self.batch):
            yield from self._run_batch([(i, jobs[i]) for i in order[start:start + self.batch]], check)

    def _run_batch(self, items, check: bool):
        cfg = self.config
        c = cfg.chunk
        shapes, motions = [], []
        for _, job in items:
            if len(job.theta) < 2:
                raise InputError(None, f"sequence {job.name} has {len(job.theta)} frames", "at least 2")
            shp = self.shape(job.beta, job.params)
            if check:
                self.check_stability(shp, job.name)
            shapes.append(shp)
            motions.append(motion_inputs(self.body, job.beta, job.theta, job.trans, cfg, burn_in=cfg.burn_in))
        n_real = len(items)
        while len(shapes) < self.batch:  # pad the batch with copies (outputs ignored): one compile
            shapes.append(shapes[0])
            motions.append(motions[0])
        lengths = [len(m.G) for m in motions[:n_real]]
        t_max = max(lengths)
        t_pad = -(-t_max // c) * c
        stack = lambda arrs: np.stack(arrs, axis=-1)
        shape = Shape(*[self._put(stack([getattr(s, f) for s in shapes])) for f in Shape._fields])

        def padded(m: Motion):
            T = len(m.G)
            pad = t_pad - T
            G = np.concatenate([m.G, np.repeat(m.G[-1:], pad, 0)])
            t = np.concatenate([m.t, np.repeat(m.t[-1:], pad, 0)])
            Ga = np.concatenate([m.Ga[1:], np.zeros((pad,) + m.Ga.shape[1:], np.float32)])
            ta = np.concatenate([m.ta[1:], np.zeros((pad,) + m.ta.shape[1:], np.float32)])
            pose = np.concatenate([m.pose, np.repeat(m.pose[-1:], pad, 0)])
            return G, t, Ga, ta, pose

        pads = [padded(m) for m in motions]
        inputs = [np.stack([p[k] for p in pads], axis=-1) for k in range(5)]  # (T_pad, ..., N)
        Ga0, ta0 = (self._put(np.stack([getattr(m, f)[0] for m in motions], -1)) for f in ("Ga", "ta"))
        if self.devices is None:
            state = initial_state(cfg, self.body_arrays, shape, Ga0, ta0)
        else:
            state = initial_state_sharded(cfg, self.devices, self._body_arrays_on_devices(), shape, Ga0, ta0)
        burn = cfg.burn_in
        for k0 in range(0, t_pad, c):
            chunk_in = tuple(self._put(x[k0:k0 + c]) for x in inputs)
            if self.devices is None:
                state, (x, delta) = run_chunk(cfg, self.body_arrays, shape, state, chunk_in)
            else:
                state, (x, delta) = run_chunk_sharded(cfg, self.devices, self._body_arrays_on_devices(), shape, state,
                                                       chunk_in)
            bad = np.asarray(state.bad_frame)[:n_real]
            if (bad >= 0).any():
                j = int(np.argmax(bad >= 0))
                vid = int(np.asarray(state.bad_vertex)[j])
                name = items[j][1].name
                region = self.regions.name_of(vid)
                frame = int(bad[j]) - burn
                when = f"frame {frame}" + (" (in the burn-in before frame 0)" if frame < 0 else "")
                raise NumericalError(f"simulation blew up in sequence {name} at {when} "
                                     f"in region {region} (vertex {vid}): non-finite or "
                                     f"|u'| > {cfg.max_speed} m/s; raise substeps or check the motion")
            yield from chunks_of(items, np.asarray(x), np.asarray(delta), k0, lengths, burn)
        strain = np.asarray(state.strain_hits)
        contact = np.asarray(state.contact_hits)
        peak = np.asarray(state.peak)
        for j, (job_id, _) in enumerate(items):
            # Counters ran over the padded tail too, but there the motion is frozen and nothing binds.
            soft_frames = max(float(np.asarray(shapes[j].soft).sum()) * lengths[j], 1.0)
            yield Done(job_id, {"frames": lengths[j] - burn, "substeps": cfg.substeps,
                                "strain_limit_fraction": float(strain[j]) / soft_frames,
                                "contact_fraction": float(contact[j]) / soft_frames,
                                "peak_displacement_m": float(peak[j])})

    def _put(self, x: np.ndarray) -> jax.Array:
        """A per-sequence array (..., N) onto the device(s): whole, or split along N over the mesh."""
        if self.devices is None:
            return jnp.asarray(x)
        return jax.device_put(x, NamedSharding(self.devices, seq_spec(x)))

    def _body_arrays_on_devices(self) -> BodyArrays:
        """The body arrays copied to every device of the device mesh once (not re-sent with each chunk)."""
        if self._replicated is None:
            self._replicated = jax.device_put(self.body_arrays, NamedSharding(self.devices, P()))
        return self._replicated

    def simulate_many(self, jobs: Sequence[Job]) -> list[SimResult]:
        """Several sequences, whole arrays in memory, in the order of `jobs` (tests, checks, small runs)."""
        return collect(self.stream(jobs), len(jobs), self.body.num_vertices)

    def simulate_one(self, job: Job) -> SimResult:
        """One sequence, whole arrays in memory."""
        return self.simulate_many([job])[0]


class SimResult(NamedTuple):
    """vertices (T, V, 3) simulated surface; offsets (T, V, 3) rest-space Delta (the input's frames)."""

    vertices: np.ndarray
    offsets: np.ndarray
    stats: dict


def chunks_of(items, x, delta, k0: int, lengths, burn: int) -> Iterator[Chunk]:
    """The Chunk events of one scan call over frames k0 .. k0 + len(x) (lead-in included) of a batch:
    x, delta (C, V, 3, N); items [(job id, Job)] of the batch's real sequences; lengths their frame
    counts with the lead-in; frames before `burn` and after a sequence's end are dropped (shared by every
    engine)."""
    for j, (job_id, _) in enumerate(items):
        lo, hi = max(k0, burn), min(k0 + len(x), lengths[j])
        if hi > lo:
            yield Chunk(job_id, lo - burn, np.ascontiguousarray(x[lo - k0:hi - k0, ..., j]),
                        np.ascontiguousarray(delta[lo - k0:hi - k0, ..., j]))


def collect(events: Iterator[Chunk | Done], num_jobs: int, num_vertices: int) -> list[SimResult]:
    """An engine's event stream gathered into whole arrays per job, in job order."""
    vs, ds, stats = [[] for _ in range(num_jobs)], [[] for _ in range(num_jobs)], [{} for _ in range(num_jobs)]
    for ev in events:
        if isinstance(ev, Chunk):
            vs[ev.job].append(ev.vertices)
            ds[ev.job].append(ev.offsets)
        else:
            stats[ev.job] = ev.stats
    cat = lambda a: np.concatenate(a) if a else np.zeros((0, num_vertices, 3), np.float32)  # noqa: E731
    return [SimResult(cat(v), cat(d), st) for v, d, st in zip(vs, ds, stats)]


def simulate(body, beta, theta, trans, params: TissueParams | None = None, config: SimConfig = SimConfig(),
             name: str = "sequence", regions: Regions | None = None) -> SimResult:
    """Simulate one sequence: beta (B,), theta (T, K, 3), trans (T, 3) at config.fps -> SimResult."""
    sim = Simulator(body, config, batch=1, regions=regions)
    return sim.simulate_one(Job(name, np.asarray(beta, np.float32), theta, trans, params))
