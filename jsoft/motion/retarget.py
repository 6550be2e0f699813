"""Retargeting motion onto a body's rig: CMU-MB BVH onto the default body, SMPL poses onto SMPL bodies.

    r = retarget(load_bvh("09_10.bvh"), jsoft.body.default())
    theta, trans, fps = r          # (T, K, 3) axis-angle, (T, 3) metres, 120.0

BVH -> body, by global rotations. Both rigs are posed by rotations that act in world-aligned frames,
but their rest poses differ: the BVH rest (all channels zero) is a T-pose with splayed thighs, the
body rests in an A-pose and `body.tpose` (K, 3) takes it to a T-pose. A binding frame B of the clip
is a T-pose of the captured skeleton (CMU clips: the synthetic frame 0). For each body joint j with
a BVH joint of the same name, with G_j(t) the BVH global rotation at frame t, G^B_j the one at the
binding frame and G^T_j the body's T-pose global rotation,
    G'_j(t) = G_j(t) (G^B_j)^-1 G^A_j
i.e. the motion's world rotation relative to its T-pose, applied on top of the body's binding pose
G^A. G^A is the body's T-pose G^T with the limb joints in `align` (upper/lower arms and legs) swung by
the smallest rotation that turns the body's bone onto the clip's binding bone (joints below keep
their T-pose local rotation), so that arms 8 deg below horizontal in CMU's T-pose (LeftArm Z -8) are
8 deg below it on the body too, and limb bones point exactly where the captured ones point; the feet
(`flat`) take their rest orientation, in which the body's soles are flat on the floor. Body
joints without a BVH counterpart keep their binding local rotation. Local rotations follow as
R'_j = (G'_parent)^-1 G'_j.

Root translation: the posed body pelvis is J0 + trans (SMPL convention), set to s * (BVH hips
position) with s = body leg length / clip leg length (pelvis joint down to the ankles, vertical, in
the T-poses).
Then the floor: CMU subjects' planted ankles sit 3-10 cm above y = 0 depending on the session, so by
default (floor="feet") the whole clip is shifted vertically so that the body's lowest foot vertex
touches the floor y = 0 in the 5th-percentile frame, i.e. on ordinary ground contacts (the feet are
posed with NumPy LBS of their few hundred vertices, see `sole_heights`). The shift is recorded in `meta`.

Clean-up of CMU quirks (recorded in `meta`): the synthetic T-pose frame 0 is dropped (detected as a
first frame whose rotations are whole numbers), frames whose channels are all zero are dropped at the ends and
bridged by interpolation inside, and the end joints that flip by up to 180 deg (fingers, thumbs, toes)
are frozen at their T-pose (end_joints="freeze"), low-passed ("smooth") or kept ("keep").
"""
from __future__ import annotations

import dataclasses

import numpy as np

from jsoft.body import hostmath
from jsoft.errors import InputError
from jsoft.motion._batch import aa_to_matrix, matrix_to_aa
from jsoft.motion.amass import SMPLMotion
from jsoft.motion.bvh import BVHMotion, global_transforms

# Other spellings of the same joints (MakeHuman's cmu_mb rig vs the CMU BVH files).
ALIASES = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1",
           "LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}
# Joints with little marker support in CMU captures (they flip by up to 180 deg).
END_JOINT_WORDS = ("Thumb", "FingerBase", "HandIndex", "HandFinger", "ToeBase")
# Limb joints whose bone direction is matched exactly at the binding pose (see the module docstring).
ALIGN_JOINTS = ("LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "LeftArm", "LeftForeArm", "RightArm", "RightForeArm")
# Leg joints: the ankles give the leg length (root joint down to the ankles).
LEG = (("LeftUpLeg", "LeftFoot"), ("RightUpLeg", "RightFoot"))
FEET = ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")
# Joints given their REST world orientation in the body's binding pose: the body's T-pose turns the
# legs by a few degrees (LHipJoint ~10 deg), which would tilt the soles ~6 deg and sink one edge of each
# foot by ~1.3 cm whenever the captured foot is flat; the rest pose stands flat on y = 0.
FLAT_JOINTS = ("LeftFoot", "RightFoot")


@dataclasses.dataclass(frozen=True)
class Retargeted:
    """A motion on a body's rig. Unpacks as `theta, trans, fps = r`.

    theta (T, K, 3) axis-angle local rotations (the body's convention), trans (T, 3) metres (posed
    pelvis = J0 + trans), fps (frames per second), joint_names (K,), meta (what was done, JSON-able).
    """

    theta: np.ndarray
    trans: np.ndarray
    fps: float
    joint_names: tuple[str, ...] = ()
    meta: dict = dataclasses.field(default_factory=dict)

    def __iter__(self):
        return iter((self.theta, self.trans, self.fps))

    @property
    def num_frames(self) -> int:
        return int(self.theta.shape[0])


def retarget(motion, body, beta=None, **kwargs) -> Retargeted:
    """A BVHMotion or SMPLMotion onto `body` (at shape beta, default the mean shape).

    BVH keyword options (see `retarget_bvh`): binding, end_joints, align, floor, drop_tpose, drop_zero.
    """
    if isinstance(motion, SMPLMotion):
        return retarget_smpl(motion, body, **kwargs)
    if isinstance(motion, BVHMotion):
        return retarget_bvh(motion, body, beta, **kwargs)
    raise TypeError(f"cannot retarget a {type(motion).__name__} (expected BVHMotion or SMPLMotion)")


def retarget_smpl(motion: SMPLMotion, body) -> Retargeted:
    """SMPL poses onto a body with the same 24 joints: the identity (no change of rig is needed)."""
    if body.num_joints != motion.theta.shape[1]:
        raise InputError(motion.path, f"{motion.theta.shape[1]}-joint SMPL poses cannot drive a {body.num_joints}-joint body",
                         "an SMPL body with the same joints")
    meta = dict(motion.meta, retarget="identity (same joint set)", source_fps=motion.fps)
    return Retargeted(np.asarray(motion.theta, np.float32), np.asarray(motion.trans, np.float32), float(motion.fps),
                      tuple(body.joint_names), meta)


# ---------------------------------------------------------------------------------------------------
# BVH


def _match_joints(body_names, bvh_names) -> list[int]:
    """For each body joint, the index of the same-named (or aliased) BVH joint, or -1."""
    index = {n: i for i, n in enumerate(bvh_names)}
    out = []
    for n in body_names:
        if n in index:
            out.append(index[n])
        elif ALIASES.get(n) in index:
            out.append(index[ALIASES[n]])
        else:
            out.append(-1)
    return out


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking direction a onto direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: any half turn about an axis perpendicular to a
        p = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def is_synthetic_tpose(motion: BVHMotion, frame: int = 0) -> bool:
    """True when a frame's rotation channels are all whole numbers, not all zero: cgspeed's added T-pose.

    Captured frames carry 4 decimals; the added T-pose is written with integers (LeftUpLeg Z -21, ...),
    while its root position copies the next frame (decimals), so position channels are not looked at.
    """
    if motion.num_frames <= frame:
        return False
    cols = [motion.channel_columns(j)[0] + i for j, ch in enumerate(motion.channels)
            for i, c in enumerate(ch) if c.endswith("rotation")]
    row = motion.data[frame, cols]
    return bool(row.size) and bool(np.all(row == np.round(row))) and bool(np.any(row != 0))


def _leg_length(names, p) -> float:
    """Mean vertical distance from the root (pelvis) joint down to the ankles in one pose (positions p)."""
    ankles = [names.index(a) for _, a in LEG if a in names]
    if not ankles:
        raise ValueError(f"no ankles found (need joints {[a for _, a in LEG]})")
    return float(np.mean(p[0, 1] - p[ankles, 1]))


def sole_heights(body, beta, rot, trans, rest=None):
    """Lowest foot-vertex height per frame, (T,) metres, or None when the body has no foot joints.

    rot (T, K, 3, 3) local rotations, trans (T, 3). Only the vertices skinned mostly to the feet and
    toes are posed (NumPy LBS of a few hundred vertices), so this is cheap for whole clips.
    """
    feet = [body.joint_index(n) for n in FEET if n in body.joint_names]
    if not feet:
        return None
    w = np.asarray(body.weights, np.float64)
    sel = np.flatnonzero(w[:, feet].sum(1) > 0.5)
    if rest is None:
        from jsoft.body.lbs import joints as body_joints

        rest = np.asarray(body_joints(body, np.asarray(beta, np.float32)), np.float64)
    beta = np.asarray(beta, np.float64)
    verts = np.asarray(body.template, np.float64)[sel] + np.asarray(body.shapedirs, np.float64)[sel] @ beta
    g, p = hostmath.forward_kinematics(body.parents, np.asarray(rot, np.float64), rest)
    used = np.flatnonzero(w[sel].sum(0) > 0)
    ws = w[sel][:, used]  # (S, U) the few joints these vertices follow
    # Vertex height = sum_u w_su (row 1 of G_u (v_s - J_u) + P_u,y): split into a part linear in v_s
    # and a per-joint constant, so no (T, S, U, 3) temporary is formed.
    g1 = g[:, used, 1, :]  # (T, U, 3)
    lin = np.sum(np.matmul(ws, g1) * verts, axis=-1)  # (S, U) @ (T, U, 3) -> (T, S, 3), one BLAS call
    const = (p[:, used, 1] - np.sum(g1 * rest[used], axis=-1)) @ ws.T
    return (lin + const).min(axis=1) + np.asarray(trans, np.float64)[:, 1]


def retarget_bvh(motion: BVHMotion, body, beta=None, *, binding="auto", end_joints: str = "freeze",
                 align=ALIGN_JOINTS, flat=FLAT_JOINTS, floor: str = "feet", drop_tpose="auto", drop_zero: bool = True,
                 smooth_hz: float = 4.0) -> Retargeted:
    """Retarget a BVH clip onto a body whose joint names match (CMU-MB onto the default body).

    binding: "auto" (frame 0 when it is the synthetic T-pose, else the rest pose), "rest", or a frame
      index: the clip frame that corresponds to the body's T-pose.
    end_joints: "freeze" | "smooth" (low-pass at smooth_hz) | "keep" for fingers, thumbs and toes.
    align: joint names whose bones are direction-matched at the binding pose (() for none).
    flat: joint names that take their rest world orientation at the binding pose (the feet: flat soles).
    floor: "feet" (shift so feet touch y = 0, see the module docstring) or "none" (scaled heights).
    drop_tpose: "auto" (drop frame 0 when synthetic), True or False. drop_zero: drop / bridge all-zero frames.
    Returns Retargeted with theta (T', K, 3), trans (T', 3), fps = motion.fps.
    """
    if body.tpose is None:
        raise InputError(None, f"body {body.info.get('name', '?')} has no tpose field",
                         "a body with rest-to-T-pose rotations (jsoft.body.default() has them)")
    names = list(body.joint_names)
    src = _match_joints(names, motion.joint_names)
    if src[0] < 0 or not any(s >= 0 for s in src[1:]):
        raise InputError(motion.path, "the clip's joint names do not match the body's rig",
                         f"joints such as {', '.join(names[:4])}")
    meta: dict = {"source": motion.path, "source_fps": motion.fps, "units": motion.meta.get("units")}

    # -- frames to keep ----------------------------------------------------------------------------
    t_all = motion.num_frames
    synthetic = is_synthetic_tpose(motion, 0)
    if binding == "auto":
        binding = 0 if synthetic else "rest"
    drop_first = synthetic if drop_tpose == "auto" else bool(drop_tpose)
    keep = np.ones(t_all, bool)
    if drop_first and t_all:
        keep[0] = False
    zero = np.all(motion.data == 0, axis=1) if drop_zero else np.zeros(t_all, bool)
    keep &= ~zero
    if not keep.any():
        raise InputError(motion.path, "no captured frames left after dropping the T-pose and all-zero frames")
    first, last = np.flatnonzero(keep)[[0, -1]]
    bridged = np.flatnonzero(~keep[first:last + 1]) + first
    meta.update(dropped_tpose_frame=bool(drop_first), zero_frames=[int(i) for i in np.flatnonzero(zero)],
                bridged_frames=[int(i) for i in bridged], frames_kept=f"{first}..{last} of {t_all}")

    # -- BVH global rotations (clip frames and binding) ----------------------------------------------
    local = np.asarray(motion.rotations, np.float64)
    if binding != "rest" and not 0 <= int(binding) < t_all:
        raise ValueError(f"binding frame {binding} is outside the clip's {t_all} frames")
    if binding == "rest":
        bind_local = np.broadcast_to(np.eye(3), local.shape[1:]).copy()
    else:
        bind_local = local[int(binding)].copy()
    local = local[first:last + 1].copy()
    end_idx = [j for j, n in enumerate(motion.joint_names) if any(w in n for w in END_JOINT_WORDS)]
    if end_joints == "freeze":
        local[:, end_idx] = bind_local[end_idx]  # at the binding pose these joints map to the body's T-pose
    elif end_joints == "smooth":
        from jsoft.motion.resample import lowpass_rotations

        aa = matrix_to_aa(local[:, end_idx])
        local[:, end_idx] = aa_to_matrix(lowpass_rotations(aa, motion.fps, smooth_hz))
    elif end_joints != "keep":
        raise ValueError(f"end_joints={end_joints!r} (expected 'freeze', 'smooth' or 'keep')")
    meta["end_joints"] = {"mode": end_joints, "joints": [motion.joint_names[j] for j in end_idx]}
    clip = motion.select_frames(slice(first, last + 1))
    g_clip, p_clip = global_transforms(clip, local)
    if binding == "rest":
        # The rest pose: offsets only (no position channels); only relative positions are used.
        bind_motion = dataclasses.replace(motion.select_frames(slice(0, 1)), translations=motion.offsets[None])
    else:
        bind_motion = motion.select_frames(slice(int(binding), int(binding) + 1))
    g_bind, p_bind = (a[0] for a in global_transforms(bind_motion, bind_local[None]))

    # -- body T-pose --------------------------------------------------------------------------------
    from jsoft.body.lbs import joints as body_joints

    beta = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
    rest = np.asarray(body_joints(body, beta), np.float64)
    g_t, p_t = hostmath.forward_kinematics(body.parents, aa_to_matrix(np.asarray(body.tpose)).astype(np.float64), rest)

    # -- the body's binding pose: its T-pose with the aligned bones turned onto the clip's ------------
    # Built top-down so that a joint below an aligned bone keeps its T-pose LOCAL rotation (a hand
    # follows its lowered forearm) and then, if aligned itself, swings its own bone into place.
    body_children: dict[int, list[int]] = {}
    for j, par in enumerate(body.parents):
        body_children.setdefault(par, []).append(j)
    g_a = np.empty_like(g_t)
    aligned = []
    for k, (n, par) in enumerate(zip(names, body.parents)):
        g_a[k] = g_t[k] if par < 0 else g_a[par] @ (g_t[par].T @ g_t[k])
        if n in flat:
            g_a[k] = np.eye(3)
            continue
        kids = body_children.get(k, [])
        if n not in align or src[k] < 0 or len(kids) != 1 or src[kids[0]] < 0:
            continue
        jc = src[kids[0]]
        if motion.parents[jc] != src[k]:
            continue
        d_bvh = p_bind[jc] - p_bind[src[k]]
        d_body = g_a[k] @ (rest[kids[0]] - rest[k])
        if np.linalg.norm(d_bvh) < 1e-6 or np.linalg.norm(d_body) < 1e-6:
            continue
        g_a[k] = _swing(d_body, d_bvh) @ g_a[k]
        aligned.append(n)
    meta["aligned_joints"] = aligned

    # -- compose globals, then back to locals --------------------------------------------------------
    t = g_clip.shape[0]
    g_new = np.empty((t, len(names), 3, 3))
    for k, par in enumerate(body.parents):
        j = src[k]
        if j >= 0:
            offset = g_bind[j].T @ g_a[k]  # (G^B_j)^-1 G^A_k, constant over time
            g_new[:, k] = g_clip[:, j] @ offset
        else:
            # No counterpart: keep the binding pose's local rotation under the (retargeted) parent.
            g_new[:, k] = g_new[:, par] @ (g_a[par].T @ g_a[k]) if par >= 0 else g_a[k]
    loc = np.empty_like(g_new)
    for k, par in enumerate(body.parents):
        loc[:, k] = g_new[:, k] if par < 0 else np.swapaxes(g_new[:, par], -1, -2) @ g_new[:, k]
    theta = matrix_to_aa(loc)

    # -- root translation: scaled by leg length, then the floor ------------------------------------
    leg_bvh = _leg_length(list(motion.joint_names), p_bind)
    leg_body = _leg_length(names, p_t)
    scale = leg_body / leg_bvh
    root_world = scale * p_clip[:, src[0]]
    trans = root_world - rest[0]
    meta.update(scale=scale, leg_length_clip_m=leg_bvh, leg_length_body_m=leg_body,
                binding=binding if binding == "rest" else int(binding))
    if floor == "feet":
        stride = max(1, int(round(motion.fps / 30.0)))  # a 30 Hz sample is plenty for a percentile
        low = sole_heights(body, beta, loc[::stride], trans[::stride], rest)
        if low is not None:
            lift = -float(np.percentile(low, 5))
            trans = trans + np.array([0.0, lift, 0.0])
            meta["floor"] = {"mode": "feet", "shift_m": lift}
        else:
            meta["floor"] = {"mode": "none (no foot joints)"}
    elif floor == "none":
        meta["floor"] = {"mode": "none"}
    else:
        raise ValueError(f"floor={floor!r} (expected 'feet' or 'none')")

    # -- bridge interior dropped frames ------------------------------------------------------------
    if len(bridged):
        from jsoft.motion.resample import resample_times

        frames = np.arange(first, last + 1)
        good = keep[first:last + 1]
        theta, trans = resample_times(theta[good], trans[good], frames[good], frames)
    return Retargeted(theta.astype(np.float32), np.asarray(trans, np.float32), float(motion.fps), tuple(names), meta)
