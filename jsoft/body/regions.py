"""Anatomical regions painted on ANY body from its rig, rest normals and positions, and shape scores.

Regions: breasts, lower belly, flanks, buttocks, thighs, posterior upper arms, chest / upper back,
cheeks (the lower face: cheeks, jowls and the fat under the jaw), calves; everything else is stiff. They
are painted in three steps:

1. every joint of the rig is mapped to a canonical body part (pelvis, spine, chest, thigh, shin, upper
   arm, ...) by its name; the CMU / MakeHuman cmu_mb rig of the default body, SMPL's 24 joints and the
   7-joint toy body are known, any other rig raises `InputError` naming the joints it did not know;
2. each vertex of the mean-shape rest mesh gets the part its skinning weights favour, a position along
   that part's bone or up the torso (relative to the rig's own joints, so any stature or proportion
   works) and its rest normal; ordered rules then label it with one region;
3. the one-hot labels are diffused over the mesh (a few neighbour-averaging passes) so that whatever is
   attached to the regions (the simulator's tissue parameters, `jsoft.sim.tissue`; the fit's solve
   weights) blends smoothly across region borders instead of jumping from one vertex to the next.

Per shape, a fatness score phi (volume / stature^2 of the shaped body, standardised against the body's
own population of N(0, I) betas) and a breast-prominence score measured on the shaped body (no sex
label needed) describe the body. Units: metres; the body is Y up, +Z forward, its left at +X.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from jsoft.body import hostmath
from jsoft.body.geometry import neighbours
from jsoft.errors import InputError

SOFT_REGIONS = ("breasts", "belly", "flanks", "buttocks", "thighs", "upper_arms", "chest", "upper_back", "cheeks",
                "calves")
STIFF = "stiff"
REGION_NAMES: tuple[str, ...] = SOFT_REGIONS + (STIFF,)

# ---------------------------------------------------------------------------------------------------
# Rigs: joint name -> canonical part. Sides come from the vertex's x coordinate, so names need none.

PARTS = ("pelvis", "spine_low", "spine_mid", "chest", "neck", "head", "thigh", "shin", "foot",
         "clavicle", "upper_arm", "forearm", "hand")
TORSO_PARTS = ("pelvis", "spine_low", "spine_mid", "chest")

_CMU = {
    "Hips": "pelvis", "LHipJoint": "pelvis", "RHipJoint": "pelvis", "LowerBack": "spine_low",
    "Spine": "spine_mid", "Spine1": "chest", "Neck": "neck", "Neck1": "neck", "Head": "head",
    "LeftUpLeg": "thigh", "LeftLeg": "shin", "LeftFoot": "foot", "LeftToeBase": "foot",
    "LeftShoulder": "clavicle", "LeftArm": "upper_arm", "LeftForeArm": "forearm", "LeftHand": "hand",
    "LeftFingerBase": "hand", "LeftHandIndex1": "hand", "LeftHandFinger1": "hand", "LThumb": "hand",
}
_CMU.update({k.replace("Left", "Right").replace("LThumb", "RThumb").replace("LHip", "RHip"): v
             for k, v in list(_CMU.items()) if k.startswith(("Left", "LThumb"))})
_SMPL = {
    "pelvis": "pelvis", "spine1": "spine_low", "spine2": "spine_mid", "spine3": "chest", "neck": "neck",
    "head": "head", "jaw": "head", "left_eye_smplhf": "head", "right_eye_smplhf": "head",
    "left_hip": "thigh", "left_knee": "shin", "left_ankle": "foot", "left_foot": "foot",
    "left_collar": "clavicle", "left_shoulder": "upper_arm", "left_elbow": "forearm", "left_wrist": "hand",
    "left_hand": "hand",
}
_SMPL.update({k.replace("left_", "right_"): v for k, v in list(_SMPL.items()) if k.startswith("left_")})
_TOY = {"pelvis": "pelvis", "spine": "chest", "head": "head", "left_hip": "thigh", "left_knee": "shin",
        "right_hip": "thigh", "right_knee": "shin"}
RIGS = {"cmu": _CMU, "smpl": _SMPL, "toy": _TOY}
# SMPL-H / SMPL-X finger joints (left_index1, ...) count as hand.
_FINGER_WORDS = ("index", "middle", "pinky", "ring", "thumb")


def joint_parts(joint_names) -> tuple[str, ...]:
    """Canonical part of each joint (K,) for a known rig; raises InputError for an unknown one.

    A rig is known when every joint name is in one of the tables (CMU / MakeHuman cmu_mb, SMPL / SMPL-H /
    SMPL-X body joints, the toy body); finger joints of SMPL-H/X count as hand.
    """
    names = tuple(joint_names)
    best, best_unknown = None, None
    for rig, table in RIGS.items():
        unknown = [n for n in names if n not in table and not (rig == "smpl" and any(w in n for w in _FINGER_WORDS))]
        if best_unknown is None or len(unknown) < len(best_unknown):
            best, best_unknown = rig, unknown
    if best_unknown:
        shown = ", ".join(best_unknown[:6]) + (" ..." if len(best_unknown) > 6 else "")
        raise InputError(None, f"unknown rig: cannot map joints {shown} to body regions",
                         "CMU joint names (Hips, LeftUpLeg, Spine1, ...), SMPL's 24 (pelvis, left_hip, ...) or the toy body's")
    table = RIGS[best]
    return tuple(table.get(n, "hand") for n in names)


# ---------------------------------------------------------------------------------------------------
# Parts that touch


def _rings(table, mask, rings: int) -> np.ndarray:
    """(V,) bool: the vertices within `rings` edges of a vertex in mask; table: `neighbours(faces, V)`."""
    idx, ok = table
    out = np.asarray(mask, bool).copy()
    for _ in range(rings):
        out = out | (out[idx] & ok).any(1)
    return out


def contact_parts(body, seam_rings: int = 3) -> dict:
    """{"thighs": (left thigh, right thigh), "arm_torso": (upper arms, torso)} vertex masks (V,) bool: the
    surfaces that touch in motion (the volume model's body-body contact, the limb clearance of retargeted
    motion and the contact measure of the validation all use these).

    A vertex belongs to the part of its largest skinning weight (the rig's canonical parts), left / right by
    the sign of its rest x; vertices within `seam_rings` edges of the other part (the shoulder seam) are
    left out of both, so only surfaces that meet by motion are compared."""
    part = _vertex_parts(body)
    left = np.asarray(body.template)[:, 0] > 0
    torso = np.isin(part, TORSO_PARTS)
    pairs = {"thighs": ((part == "thigh") & left, (part == "thigh") & ~left),
             "arm_torso": (part == "upper_arm", torso)}
    return _apart(body, pairs, seam_rings)


def tissue_contact_parts(body, seam_rings: int = 3, regions: Regions | None = None) -> dict:
    """{"breast_torso": (breasts, belly and flanks), "belly_thigh": (belly, thighs)} vertex masks (V,) bool:
    the soft regions that meet the body beneath them (a breast falling onto the abdomen, the belly onto
    the thighs in deep flexion), from `regions` (default: the mean shape's painting, `paint`), seams left
    out as in `contact_parts`. Each side is one region or part, so the pair is judged by position, not by
    part."""
    regions = paint(body) if regions is None else regions
    thigh = _vertex_parts(body) == "thigh"
    belly, breasts = regions.mask("belly"), regions.mask("breasts")
    pairs = {"breast_torso": (breasts, belly | regions.mask("flanks")), "belly_thigh": (belly, thigh)}
    return _apart(body, pairs, seam_rings)


def _vertex_parts(body) -> np.ndarray:
    """(V,) the canonical part of each vertex: its largest skinning weight's joint's (`joint_parts`)."""
    return np.asarray(joint_parts(body.joint_names))[np.argmax(np.asarray(body.weights), axis=1)]


def _apart(body, pairs: dict, seam_rings: int) -> dict:
    """The (a, b) masks of pairs without the vertices within seam_rings edges of the other side."""
    table = neighbours(body.faces, body.num_vertices)
    out = {}
    for name, (a, b) in pairs.items():
        if a.any() and b.any():
            out[name] = (a & ~_rings(table, b, seam_rings), b & ~_rings(table, a, seam_rings))
    return out


# ---------------------------------------------------------------------------------------------------
# Painting


@dataclasses.dataclass(frozen=True)
class Regions:
    """Region masks of one body (mesh connectivity and rig; independent of shape).

    names (R,) region names, REGION_NAMES order (the last is "stiff");
    label (V,) int32 hard region of each vertex (before blending);
    weights (V, R) float32 smooth region weights after diffusion, rows sum to 1.
    """

    names: tuple[str, ...]
    label: np.ndarray
    weights: np.ndarray

    def index(self, name: str) -> int:
        return self.names.index(name)

    def mask(self, name: str) -> np.ndarray:
        """(V,) bool: the vertices labelled `name`."""
        return self.label == self.index(name)

    def name_of(self, vertex: int) -> str:
        """The hard region name of one vertex (for messages)."""
        return self.names[int(self.label[vertex])]


class _Landmarks(NamedTuple):
    hip: np.ndarray  # (3,) mean of the two hip joints (thigh roots)
    hip_half_width: float
    top: float  # torso top y: shoulder joints, else neck / head joint
    half_width: float  # torso half width: |x| of the shoulder joints, else measured
    bones: dict  # part -> (start (3,), end (3,)) for the LEFT limb (x > 0); mirrored for x < 0
    head: np.ndarray | None  # head joint
    head_top: float


def part_weights(body, parts) -> np.ndarray:
    """(V, P) each vertex's skinning weight summed per canonical part (PARTS order); parts (K,) per joint."""
    w = np.asarray(body.weights, np.float64)
    onehot = np.zeros((len(parts), len(PARTS)))
    for j, p in enumerate(parts):
        onehot[j, PARTS.index(p)] = 1.0
    return w @ onehot


def _landmarks(body, verts, joints, parts, pw) -> _Landmarks:
    """Reference points of the rig, measured on the shaped rest pose."""
    parents = body.parents
    dominant = np.argmax(pw, axis=1)

    def first(part):
        """The root joint of a LEFT-side (x > 0) part: the one whose parent is of another part."""
        cand = [j for j, p in enumerate(parts) if p == part and joints[j, 0] > 1e-4]
        if not cand:
            return None
        roots = [j for j in cand if parents[j] < 0 or parts[parents[j]] != part]
        return roots[0] if roots else cand[0]

    bones = {}
    for part, nxt in (("thigh", "shin"), ("shin", "foot"), ("upper_arm", "forearm"), ("forearm", "hand")):
        j = first(part)
        if j is None:
            continue
        k = first(nxt)
        if k is not None:
            end = joints[k]
        else:  # no next part (toy knee): extend to the far end of the part's own vertices
            sel = (dominant == PARTS.index(part)) & (verts[:, 0] > 0)
            far = verts[sel][np.argmax(np.linalg.norm(verts[sel] - joints[j], axis=1))] if sel.any() else joints[j]
            end = joints[j] + 0.8 * (far - joints[j])
        bones[part] = (joints[j], end)
    hips = [j for j, p in enumerate(parts) if p == "thigh" and (parents[j] < 0 or parts[parents[j]] != "thigh")]
    if len(hips) < 2:
        raise InputError(None, "the rig has no pair of hip (thigh) joints", "a humanoid rig with two legs")
    hip = joints[hips].mean(0)
    hip_half_width = float(np.abs(joints[hips, 0]).max())
    arms = [j for j, p in enumerate(parts) if p == "upper_arm" and parts[parents[j]] != "upper_arm"]
    torso_sel = np.isin(dominant, [PARTS.index(p) for p in TORSO_PARTS])
    if arms:
        top = float(joints[arms, 1].mean())
        half_width = float(np.abs(joints[arms, 0]).mean())
    else:
        ref = [j for j, p in enumerate(parts) if p in ("neck", "head")]
        top = float(joints[ref, 1].min()) if ref else float(verts[torso_sel, 1].max())
        band = torso_sel & (np.abs(verts[:, 1] - (hip[1] + 0.7 * (top - hip[1]))) < 0.05 * (top - hip[1]) + 1e-3)
        half_width = float(np.abs(verts[band, 0]).max()) if band.any() else hip_half_width
    heads = [j for j, p in enumerate(parts) if p == "head"]
    head = joints[heads[0]] if heads else None
    head_sel = dominant == PARTS.index("head")
    head_top = float(verts[head_sel, 1].max()) if head_sel.any() else float(verts[:, 1].max())
    return _Landmarks(hip, hip_half_width, top, half_width, bones, head, head_top)


def _bone_coordinate(verts, bone):
    """Position along a LEFT-side bone (0 at its start, 1 at its end) of every vertex, mirrored for x < 0."""
    start, end = bone
    p = verts * np.where(verts[:, :1] < 0, np.array([-1.0, 1.0, 1.0]), 1.0)
    axis = end - start
    return ((p - start) @ axis) / max(float(axis @ axis), 1e-12)


def _diffuse(onehot, idx, mask, passes: int):
    """Blend labels: each pass replaces a vertex's weights by the mean of itself and its neighbours' mean."""
    w = onehot.astype(np.float64)
    deg = np.maximum(mask.sum(1, keepdims=True), 1)
    for _ in range(passes):
        nb = (w[idx] * mask[..., None]).sum(1) / deg
        w = 0.5 * w + 0.5 * nb
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def paint(body, beta=None, passes: int = 6) -> Regions:
    """Label every vertex with a region and blend the labels (see the module docstring).

    body: any `Body` with a known rig; beta (B,) the shape to paint on (default: the mean shape, so all
    shapes of one body share one painting); passes: neighbour-averaging passes of the blend.
    """
    parts = joint_parts(body.joint_names)
    beta = np.zeros(body.num_betas) if beta is None else np.asarray(beta, np.float64)
    verts = hostmath.shaped(body, beta)
    joints = hostmath.joints(body, beta)
    normals = hostmath.vertex_normals(verts, body.faces)
    pw = part_weights(body, parts)
    lm = _landmarks(body, verts, joints, parts, pw)
    dom = np.array(PARTS)[np.argmax(pw, axis=1)]
    torso_w = pw[:, [PARTS.index(p) for p in TORSO_PARTS]].sum(1)
    x, y, z = verts.T
    nx, ny, nz = normals.T
    height = max(lm.top - lm.hip[1], 1e-3)
    tau = (y - lm.hip[1]) / height  # 0 at the hips, 1 at the shoulders
    xi = np.abs(x) / max(lm.half_width, 1e-3)  # 0 on the midline, 1 under the shoulder joints
    torso = np.isin(dom, TORSO_PARTS) | (torso_w > 0.5)
    coord = {part: _bone_coordinate(verts, bone) for part, bone in lm.bones.items()}

    label = np.full(len(verts), REGION_NAMES.index(STIFF), np.int32)
    done = np.zeros(len(verts), bool)

    def put(name, sel):
        nonlocal done
        sel = sel & ~done
        label[sel] = REGION_NAMES.index(name)
        done |= sel

    if lm.head is not None:
        eta = (y - lm.head[1]) / max(lm.head_top - lm.head[1], 1e-3)
        face_front = z > lm.head[2] + 0.35 * max(lm.head_top - lm.head[1], 1e-3)
        off_midline = np.abs(x) > 0.02  # the nose and lips stay stiff
        cheek = (eta > -0.05) & face_front & (nz > 0.1) & off_midline
        # below the cheekbones: the jowls beside the mouth (the chin's midline too, below the lips) and the
        # fat under the jaw (the double chin)
        jowl = face_front & (off_midline | (eta < -0.2))
        under_jaw = (ny < -0.3) & (z > lm.head[2])
        lower = (eta > -0.7) & (eta <= -0.05) & (jowl | under_jaw)
        put("cheeks", (dom == "head") & (eta < 0.38) & (cheek | lower))
    put("breasts", torso & (tau > 0.5) & (tau < 0.88) & (nz > 0.3) & (xi > 0.12) & (xi < 0.8))
    put("chest", torso & (tau > 0.5) & (tau < 0.88) & (nz > 0.3) & (xi < 0.8))  # sternum strip
    put("upper_back", torso & (tau > 0.45) & (tau < 0.95) & (nz < -0.3) & (xi > 0.12) & (xi < 0.85))
    put("belly", torso & (tau > -0.1) & (tau < 0.45) & (nz > 0.35) & (xi < 0.8))
    put("flanks", torso & (tau > -0.05) & (tau < 0.55) & (np.abs(nx) > 0.45) & (nz > -0.45))
    if "thigh" in lm.bones:
        tb = coord["thigh"]
        thigh_len = float(np.linalg.norm(lm.bones["thigh"][1] - lm.bones["thigh"][0]))
        near_hip = (y > lm.hip[1] - 0.35 * thigh_len) & (y < lm.hip[1] + 0.25 * height)
        put("buttocks", (torso | (dom == "thigh")) & near_hip & (nz < -0.25) & (z < lm.hip[2]))
        put("thighs", (dom == "thigh") & (tb > 0.12) & (tb < 0.78))
    if "shin" in lm.bones:
        sb = coord["shin"]
        put("calves", (dom == "shin") & (sb > 0.08) & (sb < 0.65) & (nz < 0.15))
    if "upper_arm" in lm.bones:
        ab = coord["upper_arm"]
        put("upper_arms", (dom == "upper_arm") & (ab > 0.15) & (ab < 0.85) & (nz < 0.25))
    # The chest strip between the breasts only existed to keep the sternum out of "breasts".
    label[label == REGION_NAMES.index("chest")] = REGION_NAMES.index(STIFF)
    idx, mask = neighbours(body.faces, len(verts))
    onehot = np.eye(len(REGION_NAMES), dtype=np.float32)[label]
    weights = _diffuse(onehot, idx, mask, passes)
    # The blend band lies on the soft side of each border: stiff vertices stay wholly stiff (kinematic),
    # so narrow stiff strips (sternum, spine ridge) are not dissolved by the diffusion, and soft vertices
    # next to stiff skin get a reduced soft weight (they thin out towards it, see `tissue`).
    stiff = label == REGION_NAMES.index(STIFF)
    weights[stiff] = onehot[stiff]
    return Regions(REGION_NAMES, label, weights)


# ---------------------------------------------------------------------------------------------------
# Shape-dependent scores


class PopulationStats(NamedTuple):
    mean: float  # mean of volume / stature^2 (kg/m^2 at 1 kg/L) over the body's shape population
    std: float


def fat_proxy(body, beta) -> np.ndarray:
    """Volume / stature^2 (..., ) of the shaped rest body of beta (B,) or (N, B) (`hostmath.fat_proxy`)."""
    return hostmath.fat_proxy(hostmath.shaped(body, beta), body.faces)


def population_stats(body, samples: int = 256, seed: int = 0) -> PopulationStats:
    """Mean and std of the fat proxy over N(0, I) betas (the population of the body's shape space).

    A body whose metadata stores `fat_proxy_mean` / `fat_proxy_std` uses those instead. The sample is a
    property of the body, not of a run, so its generator is fixed (NumPy, seed 0) rather than derived
    from a config's seed: every run scores a shape the same way.
    """
    info = body.info
    if "fat_proxy_mean" in info and "fat_proxy_std" in info:
        return PopulationStats(float(info["fat_proxy_mean"]), float(info["fat_proxy_std"]))
    betas = np.random.default_rng(seed).normal(size=(samples, body.num_betas))
    fat = np.concatenate([fat_proxy(body, betas[i:i + 64]) for i in range(0, samples, 64)])
    return PopulationStats(float(fat.mean()), float(fat.std()))


def fatness(body, beta, stats: PopulationStats | None = None) -> np.ndarray:
    """phi (..., ): the standardised fat proxy of shape beta (0 = population mean, +2 = heavy, -2 = thin)."""
    stats = population_stats(body) if stats is None else stats
    return (fat_proxy(body, beta) - stats.mean) / stats.std


def breast_prominence(body, beta, regions: Regions | None = None) -> np.ndarray:
    """Forward protrusion (..., ) in metres of the breast region over the sternum at the same height.

    Measured on the shaped rest body: the foremost z of the breast-labelled vertices minus the foremost z
    of the midline chest strip (|x| < 1.5 cm) in the same height band. About 0 for a flat male chest,
    2-4 cm for a female body of the default shape space.
    """
    regions = paint(body) if regions is None else regions
    v = hostmath.shaped(body, beta)
    sel = regions.mask("breasts")
    if not sel.any():
        return np.zeros(v.shape[:-2])
    ys = np.asarray(body.template)[sel, 1]
    lo, hi = ys.min(), ys.max()
    t = np.asarray(body.template)
    mid = (np.abs(t[:, 0]) < 0.015) & (t[:, 1] > lo) & (t[:, 1] < hi) & (t[:, 2] > np.median(t[sel, 2]) - 0.1)
    if not mid.any():
        return np.zeros(v.shape[:-2])
    return v[..., sel, 2].max(-1) - v[..., mid, 2].max(-1)


def breast_score(prominence, full: float = 0.025) -> np.ndarray:
    """Blend weight (..., ) in [0, 1] of the female-breast design: 0 at a flat chest, 1 from `full` metres on."""
    return np.clip(np.asarray(prominence) / full, 0.0, 1.0)
