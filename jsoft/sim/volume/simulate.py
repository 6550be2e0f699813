"""The volumetric soft-tissue simulator: a tet flesh layer per body shape, Projective Dynamics per substep,
one `lax.scan` over frames for a batch of sequences of that shape (docs/measurements/volume.md).

Kinematics: node k of skin vertex i (any layer) follows vertex i's blended skinning, x^_k = A_i p_k + b_i.
The inner-surface nodes and every node of a kinematic (stiff) vertex stay there; the others are simulated.
A skin vertex ends at x_i, and its rest-space ground truth is Delta_i = A_i^-1 (x_i - A_i v_i - b_i), so
LBS(v + Delta) = x exactly (LBS is affine in the rest vertex); kinematic vertices have Delta = 0 exactly.

Forces: inertia (the inner surface moves, the flesh lags), the PD material (`jsoft.sim.volume.pd`), Rayleigh
damping relative to the skinned motion, and gravity in the world frame about the rest-pose sag:
a_ext = g - A_i g, so the template (a scan of a standing person, already sagged) is the equilibrium in the
rest pose, and a posed body (bent forward, lying, arms up) sags by the difference.

Position constraints after every global solve (`pd.project`): inner-body contact (a node sinks at most
half-way to its inner surface), a reach limit (|x - x^| <= reach x tissue depth) and, decided per frame
from the skinning itself (interpolated over the substeps), a pin: the free nodes of a tet that LBS crushes
in this frame's pose (a crease at a bent joint) follow their skinned place, with a ramp so the switch is
smooth in time. Before them, body-body contact (`jsoft.sim.volume.contact`): thigh / thigh and upper arm /
torso skin pushed apart. The flesh of a shape, its material and the settings: `jsoft.sim.volume.flesh`.
"""
from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import hostmath
from jsoft.body.lbs import has_pose_correctives
from jsoft.body.regions import Regions, paint, population_stats
from jsoft.errors import InputError, NumericalError
from jsoft.sim.core import GRAVITY
from jsoft.sim.simulator import Chunk, Done, Job, SimResult, chunks_of, collect, lead_in_affines
from jsoft.sim.tissue import TissueParams, tissue, with_base_layer
from jsoft.sim.volume import contact, pd
from jsoft.sim.volume.flesh import Shape, VolumeConfig, flesh_of, layout, shape_arrays, stack


# ---------------------------------------------------------------------------------------------------
# The compiled core: one frame of every sequence, (n, 3, N) layout


class State(NamedTuple):
    """Scan carry: x, v (n_f, 3, N) free nodes; xk (n_k, 3, N) kinematic nodes; xhat (n_f, 3, N) skinned
    positions of the free nodes; G (K, 3, 3, N), t (K, 3, N) the last frame's joint transforms; frame ();
    bad_frame (N,) first blow-up frame (-1 = fine); inverted (N,) tet-frames with det F <= 0 where the
    skinning alone leaves det > 0 (the simulator's own inversions); skin_inverted (N,) tet-frames that the
    skinning itself inverts (LBS creases; their free nodes are pinned to the skinning); min_det (N,);
    volume_change (G, N) max |V_region / V_rest - 1| over frames, skin_volume_change (G, N) the same
    under pure skinning (what LBS alone does to the flesh), excess_volume_change (G, N) max |V_region /
    V_skinned - 1| (the material's own change); peak (N,) max skin |x - x^|, m;
    rot (T, 4, N) the tets' rotations, unit quaternions (the PD local step's warm start); length (N,)
    frames of each sequence, lead-in included (the statistics skip the padding after it); pin (n_f, N) the
    crease pin (`_pin`) at the last frame's pose; x_old, v_old (n_f, 3, N) the free nodes one step
    earlier (the BDF2 history; implicit Euler ignores them); pressure (G, N) the regions' pressures, Pa
    (`pd.region_pressure`; zero when VolumeConfig.pressure is 0)."""

    x: jax.Array
    v: jax.Array
    xk: jax.Array
    xhat: jax.Array
    G: jax.Array
    t: jax.Array
    frame: jax.Array
    bad_frame: jax.Array
    inverted: jax.Array
    skin_inverted: jax.Array
    min_det: jax.Array
    volume_change: jax.Array
    skin_volume_change: jax.Array
    excess_volume_change: jax.Array
    peak: jax.Array
    rot: jax.Array
    length: jax.Array
    pin: jax.Array
    x_old: jax.Array
    v_old: jax.Array
    pressure: jax.Array


def _blend(weights, G, t):
    """Per-node affine transforms (n, 3, 3, N), (n, 3, N) from joint ones, one matmul."""
    k = G.shape[0]
    gt = jnp.concatenate([G.reshape(k, -1), t.reshape(k, -1)], axis=1)
    out = weights @ gt
    n, m = weights.shape[0], G.shape[-1]
    return out[:, : 9 * m].reshape(n, 3, 3, m), out[:, 9 * m:].reshape(n, 3, m)


def _apply(a, p):
    """a (n, 3, 3, N) times rest points p (n, 3, S) -> (n, 3, N) (written out: an einsum is a batched dot)."""
    return sum(a[:, :, j] * p[:, j, None] for j in range(3))


def _gravity_frame(shape: Shape, nf: int, G, g):
    """(n_f, 3, N) A_i g of the free nodes: the skinning's rotation part applied to g, blended per node."""
    gk = sum(G[:, :, j] * g[j] for j in range(3))  # (K, 3, N)
    return (shape.weights[:nf] @ gk.reshape(gk.shape[0], -1)).reshape(nf, 3, -1)


def _skinned(shape: Shape, G, t):
    a, b = _blend(shape.weights, G, t)
    return a, _apply(a, shape.rest) + b


def _skinned_det(shape: Shape, xh):
    """det F (T, N) of every kept tet under pure skinning (xh (n, 3, N), all nodes in solver order)."""
    return pd.det3(pd.deformation(xh[shape.sys.tets], shape.sys.grad))


def _pin(cfg: VolumeConfig, shape: Shape, j_hat):
    """(n_f, N) how far each free node follows its skinning this step: 1 on a tet whose skinned volume ratio
    is at most cfg.crease, 0 from cfg.crease + 0.3 (the ramp keeps the switch smooth in time)."""
    nf = shape.sys.mass.shape[0]
    per_tet = jnp.clip((cfg.crease + 0.3 - j_hat) / 0.3, 0.0, 1.0)
    pad = jnp.concatenate([per_tet, jnp.zeros((1,) + per_tet.shape[1:], per_tet.dtype)])
    return jnp.max(pad[shape.sys.node_tets[:nf]], axis=1)


def _frame(cfg: VolumeConfig, shape: Shape, state: State, inputs):
    G, t = inputs  # (K, 3, 3, N), (K, 3, N) of the new frame
    par = cfg.params()
    S, h = cfg.substeps, par.h
    nf = state.x.shape[0]
    g = jnp.asarray(GRAVITY, jnp.float32)
    # The frame's end pose is skinned once (the statistics need it too). A substep's skinned positions and
    # gravity term are interpolated from the last frame's: the joint transforms are, and skinning is affine
    # in them, so that is exact. The crease pin is interpolated too, where it was recomputed from the
    # interpolated pose (the skinned det of every kept tet costs about one PD iteration per substep).
    a, xh = _skinned(shape, G, t)
    j_hat = _skinned_det(shape, xh)
    pin_new = _pin(cfg, shape, j_hat) if cfg.crease > 0 else state.pin
    xh_old = jnp.concatenate([state.xhat, state.xk])
    partners = contact.frame_partners(shape.pairs, xh) if cfg.body_contact else None
    ag_old, ag_new = _gravity_frame(shape, nf, state.G, g), _gravity_frame(shape, nf, G, g)

    def substep(s, carry):
        x, v, xk, xhat, rot, x_old, v_old, prs = carry
        alpha = (s + 1).astype(jnp.float32) / S
        xs = (1.0 - alpha) * xh_old + alpha * xh
        xk_new, xhat_new = xs[nf:], xs[:nf]
        a_ext = jnp.zeros_like(x)
        if cfg.gravity:
            a_ext = g[None, :, None] - ((1.0 - alpha) * ag_old + alpha * ag_new)
        pin = (1.0 - alpha) * state.pin + alpha * pin_new
        axis = xhat_new - xk_new[shape.inner]  # from the inner surface out to the skinned node
        depth = jnp.sqrt(jnp.sum(axis * axis, axis=1))
        # The pin contracts a node's offset by 1 - w after every solve: per substep 1 - (1 - w)^(1/S), so a
        # frame's S substeps contract it by 1 - w whatever S is (the same pin at 1 substep).
        pin_step = pin if S == 1 else 1.0 - (1.0 - pin) ** (1.0 / S)
        hold = (xhat_new, pin_step, shape.reach, axis / jnp.maximum(depth, 1e-9)[:, None, :],
                depth if cfg.contact else jnp.full_like(depth, 1e3))
        push = None if partners is None else (lambda xf: contact.push(xf, xk_new, shape.pairs, partners, pin))
        pre = push
        if cfg.side_margin:
            planes = pd.side_planes(shape.sys, xk_new, xhat_new, cfg.side_margin)
            pre = (lambda xf: pd.side_bound(shape.sys, xf if push is None else push(xf), planes))
        x_new, v_new, _, rot, (x_old, v_old), prs = pd.step(shape.sys, par, x, v, xk, xk_new, (xhat_new - xhat) / h,
                                                            a_ext, rot, hold, (x_old, v_old), pre, prs)
        return x_new, v_new, xk_new, xhat_new, rot, x_old, v_old, prs

    x, v, xk, xhat, rot, x_old, v_old, prs = jax.lax.fori_loop(
        0, S, substep, (state.x, state.v, state.xk, state.xhat, state.rot, state.x_old, state.v_old, state.pressure))
    x_all = jnp.concatenate([x, xk])
    j = pd.det3(pd.deformation(x_all[shape.sys.tets], shape.sys.grad))  # once per frame, not per substep
    skin = x_all[shape.skin]
    u = skin - xh[shape.skin]
    a_skin = a[shape.skin]
    # Delta = A^-1 u = cof(A)^T u / det A (closed form); exactly 0 on kinematic skin.
    cof = pd.cofactor(a_skin)
    delta = sum(cof[:, c] * u[:, c, None] for c in range(3)) / pd.det3(a_skin)[:, None, :]
    delta = delta * shape.skin_free[:, None, None]
    sys = shape.sys
    vol_rest = jnp.maximum(sys.group_volume, 1e-30)

    def change_of(vol, ref):  # (G, N) |V / V_ref - 1|
        return jnp.where(sys.group_volume > 0, jnp.abs(vol / jnp.maximum(ref, 1e-30) - 1.0), 0.0)

    v_sim, v_skin = pd.region_volumes(sys, j), pd.region_volumes(sys, j_hat)

    speed2 = jnp.max(jnp.sum(v * v, axis=1), axis=0)  # (N,)
    finite = jnp.isfinite(speed2) & jnp.all(jnp.isfinite(delta), axis=(0, 1))
    bad = ~finite | (speed2 > cfg.max_speed ** 2)
    first = bad & (state.bad_frame < 0)
    # A sequence that blew up is parked on its skinning (zero offsets, fresh rotations) for the rest of
    # the batch: its output is dropped, and no NaN or runaway state stays in the scan.
    dead = bad | (state.bad_frame >= 0)
    x, x_old = jnp.where(dead[None, None], xhat, x), jnp.where(dead[None, None], xhat, x_old)
    v, v_old = jnp.where(dead[None, None], 0.0, v), jnp.where(dead[None, None], 0.0, v_old)
    delta = jnp.where(dead[None, None], 0.0, delta)
    skin = jnp.where(dead[None, None], xh[shape.skin], skin)
    rot = jnp.where(dead[None, None], jnp.array([1.0, 0.0, 0.0, 0.0], x.dtype)[None, :, None], rot)
    prs = jnp.where(dead[None], 0.0, prs)
    # Bookkeeping over the output frames only: the lead-in's point-reflected poses bend joints past
    # their range (hyperextended knees), where the skinning alone inverts ~1,000 tets (measured).
    # and not in the padding after a sequence's end (its frozen last pose is a sudden stop).
    live = (state.frame + 1 >= cfg.burn_in) & (state.frame + 1 < state.length)  # (N,)
    count = lambda c: jnp.where(live, jnp.sum(c, axis=0, dtype=jnp.int32), 0)  # noqa: E731
    during = lambda new, old: jnp.where(live, new, old)  # noqa: E731
    new = State(x, v, xk, xhat, G, t, state.frame + 1, jnp.where(first, state.frame, state.bad_frame),
                state.inverted + count((j <= 0) & (j_hat > 0)), state.skin_inverted + count(j_hat <= 0),
                during(jnp.minimum(state.min_det, jnp.min(j, 0)), state.min_det),
                during(jnp.maximum(state.volume_change, change_of(v_sim, vol_rest)), state.volume_change),
                during(jnp.maximum(state.skin_volume_change, change_of(v_skin, vol_rest)), state.skin_volume_change),
                during(jnp.maximum(state.excess_volume_change, change_of(v_sim, v_skin)), state.excess_volume_change),
                during(jnp.maximum(state.peak, jnp.sqrt(jnp.max(jnp.sum(u * u, axis=1), axis=0))), state.peak), rot,
                state.length, pin_new, x_old, v_old, prs)
    return new, (skin, delta)


@functools.partial(jax.jit, static_argnames=("cfg",), donate_argnames=("state",))
def _run_chunk(cfg: VolumeConfig, shape: Shape, state: State, inputs):
    return jax.lax.scan(lambda st, x: _frame(cfg, shape, st, x), state, inputs)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _start(cfg: VolumeConfig, shape: Shape, G0, t0, G1, t1, length) -> State:
    """Every node on its skinned position at frame 0, moving with the skinned velocity (frame 0 -> 1)."""
    nf = shape.sys.mass.shape[0]
    _, x0 = _skinned(shape, G0, t0)
    _, x1 = _skinned(shape, G1, t1)
    n = G0.shape[-1]
    zi = jnp.zeros((n,), jnp.int32)
    rot = pd.start_rotation(pd.deformation(x0[shape.sys.tets], shape.sys.grad))
    zg = jnp.zeros((shape.sys.group_volume.shape[0], n), jnp.float32)
    pin = _pin(cfg, shape, _skinned_det(shape, x0)) if cfg.crease > 0 else jnp.zeros((nf, n), jnp.float32)
    v0 = (x1[:nf] - x0[:nf]) * cfg.fps
    return State(x0[:nf], v0, x0[nf:], x0[:nf], G0, t0, jnp.zeros((), jnp.int32), zi - 1, zi, zi,
                 jnp.ones((n,), jnp.float32), zg, zg, zg, jnp.zeros((n,), jnp.float32), rot, length, pin,
                 *pd.start_history(x0[:nf], v0, cfg.params().h), zg)


# ---------------------------------------------------------------------------------------------------
# Driving the core


class VolumeSimulator:
    """Batches of sequences on one body: with the sparse solve (config.cg) a batch mixes shapes, with the
    dense inverse the sequences of one shape share one prefactored global matrix.

        sim = VolumeSimulator(body, VolumeConfig(), batch=8)
        for event in sim.stream(jobs): ...     # jsoft.sim.simulator Chunk / Done events, as the surface model

    betas: the shapes that will be simulated besides the mean one (a tet that one of them inverts at rest
    makes its soft vertices kinematic for all, within `VolumeConfig.repair`; a shape not listed that has
    such a tet is an InputError when its batch starts).
    """

    def __init__(self, body, config: VolumeConfig = VolumeConfig(), batch: int = 8, regions: Regions | None = None,
                 betas: Sequence | None = None):
        if config.burn_in < 1:
            raise InputError(None, f"burn_in = {config.burn_in}", "burn_in >= 1 (frame 0 is the start state)")
        if has_pose_correctives(body):
            raise InputError(None, f"body {body.info.get('name', 'body')} has pose correctives",
                             "a body without them (the volume model does not move its rest nodes per pose yet)")
        self.body = body
        self.config = config
        self.batch = int(batch)
        self.name = str(body.info.get("name", "body"))
        self.regions = paint(body) if regions is None else regions
        self._stats = population_stats(body)
        zero = np.zeros(body.num_betas)
        mean = self.tissue(zero)
        # One layout for every shape to be simulated (one compile): made valid for the mean shape and `betas`.
        shapes = [zero] + [np.asarray(b, np.float64) for b in (() if betas is None else betas)]
        fleshes = [flesh_of(body, b, self.tissue(b), config, self.name) for b in shapes]
        self.layout = layout(fleshes, mean.soft, config, self.name)
        self._shapes: dict[bytes, Shape] = {}

    def tissue(self, beta) -> TissueParams:
        params, info = tissue(self.body, beta, self.regions, stats=self._stats)
        if self.config.base_thickness <= 0:
            return params
        return with_base_layer(self.body, params, info.phi, self.config.base_thickness, self.config.base_freq)

    def shape(self, beta, params: TissueParams | None = None, name: str | None = None) -> Shape:
        """The solver arrays of shape beta (cached per beta when params is None)."""
        beta = np.asarray(beta, np.float64)
        key = beta.tobytes()
        if params is None and key in self._shapes:
            return self._shapes[key]
        out = shape_arrays(self.body, beta, self.tissue(beta) if params is None else params, self.layout,
                           self.regions, self.config, name or self.name)
        if params is None:
            self._shapes[key] = out
        return out

    def stream(self, jobs: Sequence[Job], keep_going: bool = False) -> Iterator[Chunk | Done]:
        """Simulate `jobs` in batches, longest first: batches mix shapes (each sequence its own solver arrays)
        with the sparse solve (config.cg), with the dense inverse they hold one shape (and tissue
        parameters) each.

        A blow-up raises NumericalError naming the sequence and frame; with keep_going it ends only that
        sequence: its Done comes at once with stats {"error": message, "frame": f} (chunks already sent
        for it are the caller's to drop) and the rest of the batch goes on."""
        groups: dict[tuple, list[int]] = {}
        for i, job in enumerate(jobs):
            key = (np.asarray(job.beta, np.float64).tobytes(), id(job.params) if job.params is not None else None)
            groups.setdefault(() if self.config.cg else key, []).append(i)
        for ids in groups.values():
            ids = sorted(ids, key=lambda i: -len(jobs[i].theta))
            for s in range(0, len(ids), self.batch):
                yield from self._run_batch([(i, jobs[i]) for i in ids[s:s + self.batch]], keep_going)

    def _run_batch(self, items, keep_going: bool = False):
        cfg, c = self.config, self.config.chunk
        shapes = [self.shape(job.beta, job.params, job.name) for _, job in items]
        shape = stack(shapes + [shapes[0]] * (self.batch - len(items)))
        motions = []
        for _, job in items:
            theta, trans = np.asarray(job.theta, np.float64), np.asarray(job.trans, np.float64)
            if theta.ndim != 3 or theta.shape[1:] != (self.body.num_joints, 3) or trans.shape != (len(theta), 3) \
                    or len(theta) < 2:
                raise InputError(None, f"sequence {job.name}: motion of shape theta {theta.shape}, trans {trans.shape}",
                                 f"theta (T >= 2, {self.body.num_joints}, 3) and trans (T, 3)")
            motions.append(lead_in_affines(*hostmath.joint_affines(self.body, job.beta, theta, trans), cfg.burn_in))
        n_real = len(items)
        motions += [motions[0]] * (self.batch - n_real)  # padding copies: one compile
        lengths = [len(m[0]) for m in motions[:n_real]]
        t_pad = -(-(max(lengths) - 1) // c) * c + 1  # the start state is frame 0, the scan runs 1 .. t_pad - 1
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], t_pad - len(a), 0)])  # noqa: E731
        G = np.stack([pad(m[0]) for m in motions], -1).astype(np.float32)  # (T, K, 3, 3, N)
        t = np.stack([pad(m[1]) for m in motions], -1).astype(np.float32)
        state = _start(cfg, shape, jnp.asarray(G[0]), jnp.asarray(t[0]), jnp.asarray(G[1]), jnp.asarray(t[1]),
                       jnp.asarray(np.array([len(m[0]) for m in motions], np.int32)))
        burn = cfg.burn_in
        failed: set[int] = set()
        for k0 in range(1, t_pad, c):
            state, (x, delta) = _run_chunk(cfg, shape, state, (jnp.asarray(G[k0:k0 + c]), jnp.asarray(t[k0:k0 + c])))
            bad = np.asarray(state.bad_frame)[:n_real]
            # A blow-up in the frozen padding after a sequence is not that sequence's.
            bad = np.where(bad + 1 < np.asarray(lengths), bad, -1)
            for j in np.flatnonzero(bad >= 0):
                if j in failed:
                    continue
                frame = int(bad[j]) + 1 - burn
                when = f"frame {frame}" + (" (in the lead-in before frame 0)" if frame < 0 else "")
                message = (f"volume simulation blew up in sequence {items[j][1].name} at {when}: non-finite or "
                           f"|v| > {cfg.max_speed} m/s; raise substeps / iterations or check the motion")
                if not keep_going:
                    raise NumericalError(message)
                failed.add(int(j))
                yield Done(items[j][0], {"error": message, "frame": frame, "frames": lengths[j] - burn})
            gone = {items[j][0] for j in failed}
            yield from (ch for ch in chunks_of(items, np.asarray(x), np.asarray(delta), k0, lengths, burn)
                        if ch.job not in gone)
        vol, skin_vol = np.asarray(state.volume_change), np.asarray(state.skin_volume_change)
        excess = np.asarray(state.excess_volume_change)
        names = self.regions.names
        groups = [g for g in range(len(names)) if float(np.asarray(shape.sys.group_volume)[g].min()) > 0]
        for j, (job_id, _) in enumerate(items):
            if j in failed:
                continue
            yield Done(job_id, {"frames": lengths[j] - burn, "substeps": cfg.substeps, "iterations": cfg.iterations,
                                "inverted_tet_frames": int(np.asarray(state.inverted)[j]),
                                "skinning_inverted_tet_frames": int(np.asarray(state.skin_inverted)[j]),
                                "min_det": float(np.asarray(state.min_det)[j]),
                                "peak_displacement_m": float(np.asarray(state.peak)[j]),
                                "volume_change": {names[g]: float(vol[g, j]) for g in groups},
                                "skinning_volume_change": {names[g]: float(skin_vol[g, j]) for g in groups},
                                "excess_volume_change": {names[g]: float(excess[g, j]) for g in groups}})

    def simulate_one(self, job: Job) -> SimResult:
        """One sequence as whole arrays: SimResult (vertices (T, V, 3), offsets (T, V, 3), stats)."""
        return collect(self.stream([job]), 1, self.body.num_vertices)[0]
