"""Retargeting motion between rigs: CMU-MB BVH onto the default body or an SMPL-family body, SMPL /
SMPL+H / SMPL-X sequences (AMASS) onto SMPL-family bodies or the default CMU-rig body.

    r = retarget(load_bvh("09_10.bvh"), jsoft.body.default())
    theta, trans, fps = r          # (T, K, 3) axis-angle, (T, 3) metres, 120.0
    r = retarget(load_amass("01_01_poses.npz"), jsoft.body.default())    # AMASS on the CMU rig

Between SMPL-family rigs the poses go over by joint name (`retarget_smpl`). Between other rigs, a
source goes onto a body by global rotations, described here for BVH (an SMPL source works the same
way, with SMPL's zero pose as its binding T-pose and joints matched through CMU_TO_SMPL). Both rigs
are posed by rotations that act in world-aligned frames, but their rest poses differ: the BVH rest (all channels zero) is a T-pose with splayed thighs, the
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
from jsoft.motion.amass import (
    FAMILY_JOINTS,
    FAMILY_NAMES,
    SMPLMotion,
    body_family,
    compatible_shapes,
    family_parents,
    joints_at,
    to_family,
)
from jsoft.motion.bvh import BVHMotion, global_transforms

# Other spellings of the same joints (MakeHuman's cmu_mb rig vs the CMU BVH files).
ALIASES = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1",
           "LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}
# The same joints in the CMU-MB rig and the SMPL family (smplx's names; SMPL+H / SMPL-X share the first
# 22): each pair rotates the same bone (SMPL's left_hip turns the thigh, as CMU's LeftUpLeg does).
# CMU's LHipJoint / RHipJoint, Neck1 and the finger joints have no SMPL counterpart and follow their parent.
CMU_TO_SMPL = {"Hips": "pelvis", "LeftUpLeg": "left_hip", "LeftLeg": "left_knee", "LeftFoot": "left_ankle",
               "LeftToeBase": "left_foot", "RightUpLeg": "right_hip", "RightLeg": "right_knee",
               "RightFoot": "right_ankle", "RightToeBase": "right_foot", "LowerBack": "spine1", "Spine": "spine2",
               "Spine1": "spine3", "Neck": "neck", "Head": "head", "LeftShoulder": "left_collar",
               "LeftArm": "left_shoulder", "LeftForeArm": "left_elbow", "LeftHand": "left_wrist",
               "RightShoulder": "right_collar", "RightArm": "right_shoulder", "RightForeArm": "right_elbow",
               "RightHand": "right_wrist"}
SMPL_TO_CMU = {v: k for k, v in CMU_TO_SMPL.items()}
# Joints with little marker support in CMU captures (they flip by up to 180 deg).
END_JOINT_WORDS = ("Thumb", "FingerBase", "HandIndex", "HandFinger", "ToeBase")
# Limb joints whose bone direction is matched exactly at the binding pose (see the module docstring),
# named in either rig.
ALIGN_JOINTS = ("LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "LeftArm", "LeftForeArm", "RightArm", "RightForeArm",
                "left_hip", "left_knee", "right_hip", "right_knee", "left_shoulder", "left_elbow", "right_shoulder",
                "right_elbow")
# The ankles give the leg length (root joint down to the ankles).
ANKLES = ("LeftFoot", "RightFoot", "left_ankle", "right_ankle")
FEET = ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase", "left_ankle", "right_ankle", "left_foot", "right_foot")
# Joints given their REST world orientation in the body's binding pose: the body's T-pose turns the
# legs by a few degrees (LHipJoint ~10 deg), which would tilt the soles ~6 deg and sink one edge of each
# foot by ~1.3 cm whenever the captured foot is flat; the rest pose stands flat on y = 0.
FLAT_JOINTS = ("LeftFoot", "RightFoot", "left_ankle", "right_ankle")
# Rest joints (m, Y up, facing +Z) of an average SMPL body, the first 22 joints that SMPL, SMPL+H and
# SMPL-X share: rounded, approximate, used for bone directions and leg length when no SMPL-family body
# is given (`source_body=`). The pelvis is PELVIS_APPROX.
SMPL_REST_APPROX = np.array([
    [0.0, -0.24, 0.028], [0.06, -0.33, 0.015], [-0.06, -0.33, 0.015], [0.0, -0.13, 0.0], [0.1, -0.71, 0.01],
    [-0.1, -0.71, 0.01], [0.0, 0.01, 0.01], [0.085, -1.11, -0.03], [-0.085, -1.11, -0.03], [0.0, 0.065, 0.03],
    [0.115, -1.165, 0.09], [-0.115, -1.165, 0.09], [0.0, 0.28, -0.01], [0.075, 0.19, 0.0], [-0.075, 0.19, 0.0],
    [0.0, 0.37, 0.04], [0.17, 0.23, -0.015], [-0.17, 0.23, -0.015], [0.43, 0.21, -0.035], [-0.43, 0.21, -0.035],
    [0.68, 0.22, -0.035], [-0.68, 0.22, -0.035]])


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

    Keyword options: see `retarget_bvh` (BVH) and `retarget_smpl` (SMPL-family sequences).
    """
    if isinstance(motion, SMPLMotion):
        return retarget_smpl(motion, body, beta, **kwargs)
    if isinstance(motion, BVHMotion):
        return retarget_bvh(motion, body, beta, **kwargs)
    raise TypeError(f"cannot retarget a {type(motion).__name__} (expected BVHMotion or SMPLMotion)")


def retarget_smpl(motion: SMPLMotion, body, beta=None, *, source_body=None, hands: str = "index1",
                  align=ALIGN_JOINTS, flat=FLAT_JOINTS, floor: str = "feet") -> Retargeted:
    """An SMPL / SMPL+H / SMPL-X sequence onto `body`.

    A body of the SMPL family gets the poses by joint name (`to_family`: the identity for the same
    family, an explicit conversion recorded in meta["retarget"] otherwise; hands as there) and the
    translation that keeps the posed pelvis where the sequence has it: trans' = pelvis + trans - J0'
    (J0' of the body at beta; with beta None and the same family, trans is kept: the sequence's shape).
    Any other body (the default CMU-rig body) is driven like a BVH clip (module docstring): SMPL's rest
    pose is its binding T-pose, joints matched through CMU_TO_SMPL, limb bones direction-matched, root
    path scaled by leg length, feet put on the floor. The SMPL rest joints come from `source_body` (an
    SMPL-family body, at the sequence's betas) or SMPL_REST_APPROX.
    """
    meta = dict(motion.meta, source_fps=motion.fps)
    family = body_family(body)
    if family is not None:
        theta, note = to_family(motion.theta, motion.family, family, hands)
        posed_pelvis = np.asarray(motion.pelvis, np.float64) + motion.trans
        if beta is None and family == motion.family:
            trans = np.asarray(motion.trans, np.float64)
        else:
            from jsoft.body.lbs import joints as body_joints

            b = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
            trans = posed_pelvis - np.asarray(body_joints(body, b)[0], np.float64)
            if family != motion.family:
                note += f"; the sequence's {len(motion.betas)} betas are not used (another shape space)"
        meta["retarget"] = "identity (same joint set)" if family == motion.family else note
        return Retargeted(theta.astype(np.float32), trans.astype(np.float32), float(motion.fps), tuple(body.joint_names), meta)

    k = len(SMPL_REST_APPROX)  # the 22 body joints every family shares (same names and parents)
    parents = family_parents("smpl")[:k]
    if source_body is not None:
        if not compatible_shapes(motion.family, body_family(source_body)):
            raise InputError(motion.path, f"source_body is not a body of the {FAMILY_NAMES[motion.family]} sequence's shape space",
                             f"an {FAMILY_NAMES[motion.family]} body (SMPL and SMPL+H share shapes)")
        rest = joints_at(source_body, motion.betas)[:k]
        meta["source_rest"] = "joints of the given source body at the sequence's betas"
    else:
        rest = SMPL_REST_APPROX
        meta["source_rest"] = "SMPL_REST_APPROX (approximate average SMPL joints)"
    names = FAMILY_JOINTS["smpl"][:k]
    src = _match_joints(body.joint_names, names)
    if src[0] < 0 or not any(j >= 0 for j in src[1:]):
        raise InputError(motion.path, f"the body's joints ({', '.join(body.joint_names[:4])}, ...) match no SMPL joint",
                         "an SMPL-family body or a CMU-MB rig body (jsoft.body.default())")
    g, p = hostmath.forward_kinematics(parents, aa_to_matrix(motion.theta[:, :k]).astype(np.float64), rest)
    root = np.asarray(motion.pelvis, np.float64) + motion.trans
    meta["retarget"] = f"{FAMILY_NAMES[motion.family]} -> {body.info.get('rig', 'body')} by joint correspondence and bone directions"
    theta, trans = _onto_body(body, beta, src, g, np.broadcast_to(np.eye(3), (k, 3, 3)), rest, root, parents,
                              _ankles(names), motion.fps, align, flat, floor, meta)
    meta["binding"] = "rest (SMPL's zero pose)"
    return Retargeted(theta.astype(np.float32), np.asarray(trans, np.float32), float(motion.fps), tuple(body.joint_names), meta)


# ---------------------------------------------------------------------------------------------------
# Between rigs: BVH onto a body, SMPL onto a CMU-rig body


def _match_joints(body_names, source_names) -> list[int]:
    """For each body joint, the index of the same-named, aliased or corresponding source joint, or -1."""
    index = {n: i for i, n in enumerate(source_names)}
    out = []
    for n in body_names:
        for cand in (n, ALIASES.get(n), CMU_TO_SMPL.get(n), SMPL_TO_CMU.get(n)):
            if cand in index:
                out.append(index[cand])
                break
        else:
            out.append(-1)
    return out


def _ankles(names) -> list[int]:
    return [i for i, n in enumerate(names) if n in ANKLES]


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


def _leg_length(ankles, p) -> float:
    """Mean vertical distance from the root (pelvis) joint down to the ankles in one pose (positions p)."""
    if not ankles:
        raise ValueError(f"no ankles found (need joints among {ANKLES})")
    return float(np.mean(p[0, 1] - p[ankles, 1]))


def _tpose(body) -> np.ndarray:
    """(K, 3) rotations from the body's rest pose to a T-pose: its `tpose`, zero for SMPL (rests in a T-pose)."""
    if body.tpose is not None:
        return np.asarray(body.tpose)
    if body_family(body) is not None:
        return np.zeros((body.num_joints, 3), np.float32)
    raise InputError(None, f"body {body.info.get('name', '?')} has no tpose field",
                     "a body with rest-to-T-pose rotations (jsoft.body.default() has them) or an SMPL-family body")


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

    theta, trans = _onto_body(body, beta, src, g_clip, g_bind, p_bind, p_clip[:, src[0]], motion.parents,
                              _ankles(motion.joint_names), motion.fps, align, flat, floor, meta)
    meta["binding"] = binding if binding == "rest" else int(binding)

    # -- bridge interior dropped frames ------------------------------------------------------------
    if len(bridged):
        from jsoft.motion.resample import resample_times

        frames = np.arange(first, last + 1)
        good = keep[first:last + 1]
        theta, trans = resample_times(theta[good], trans[good], frames[good], frames)
    return Retargeted(theta.astype(np.float32), np.asarray(trans, np.float32), float(motion.fps), tuple(names), meta)


def _onto_body(body, beta, src, g_src, g_bind, p_bind, root_src, src_parents, src_ankles, fps, align, flat, floor, meta):
    """theta (T, K, 3), trans (T, 3) on `body` from a source rig's motion (the module docstring's recipe).

    src[k]: the source joint of body joint k (-1: none); g_src (T, J, 3, 3) source world rotations per
    frame; g_bind (J, 3, 3), p_bind (J, 3) at the binding (T-)pose; root_src (T, 3) source root world
    positions (m); src_parents, src_ankles: the source's tree and ankle joints. Fills meta.
    """
    from jsoft.body.lbs import joints as body_joints

    names = list(body.joint_names)
    beta = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
    rest = np.asarray(body_joints(body, beta), np.float64)
    g_t, p_t = hostmath.forward_kinematics(body.parents, aa_to_matrix(_tpose(body)).astype(np.float64), rest)

    # -- the body's binding pose: its T-pose with the aligned bones turned onto the source's ----------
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
        if src_parents[jc] != src[k]:
            continue
        d_src = p_bind[jc] - p_bind[src[k]]
        d_body = g_a[k] @ (rest[kids[0]] - rest[k])
        if np.linalg.norm(d_src) < 1e-6 or np.linalg.norm(d_body) < 1e-6:
            continue
        g_a[k] = _swing(d_body, d_src) @ g_a[k]
        aligned.append(n)
    meta["aligned_joints"] = aligned

    # -- compose globals, then back to locals --------------------------------------------------------
    t = g_src.shape[0]
    g_new = np.empty((t, len(names), 3, 3))
    for k, par in enumerate(body.parents):
        j = src[k]
        if j >= 0:
            g_new[:, k] = g_src[:, j] @ (g_bind[j].T @ g_a[k])  # (G^B_j)^-1 G^A_k, constant over time
        else:
            # No counterpart: keep the binding pose's local rotation under the (retargeted) parent.
            g_new[:, k] = g_new[:, par] @ (g_a[par].T @ g_a[k]) if par >= 0 else g_a[k]
    loc = np.empty_like(g_new)
    for k, par in enumerate(body.parents):
        loc[:, k] = g_new[:, k] if par < 0 else np.swapaxes(g_new[:, par], -1, -2) @ g_new[:, k]
    theta = matrix_to_aa(loc)

    # -- root translation: scaled by leg length, then the floor ------------------------------------
    leg_src = _leg_length(src_ankles, p_bind)
    leg_body = _leg_length(_ankles(names), p_t)
    scale = leg_body / leg_src
    trans = scale * np.asarray(root_src, np.float64) - rest[0]
    meta.update(scale=scale, leg_length_clip_m=leg_src, leg_length_body_m=leg_body)
    if floor == "feet":
        stride = max(1, int(round(fps / 30.0)))  # a 30 Hz sample is plenty for a percentile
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
    return theta, trans
