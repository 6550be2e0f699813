"""Writers of synthetic SMPL-family model files in the real layouts (no licensed data).

The `.pkl` writers reproduce what the official files hold: a pickle of a dict with the 14 SMPL keys,
`shapedirs` as a chumpy `Ch` object (module `chumpy.ch`, state {'x': array, ...}), `J_regressor` as a
scipy.sparse csc matrix pickled under module `scipy.sparse.csc`, and kintree_table[0, 0] = 4294967295.
`py2_pickle_bytes` writes them as Python 2 did (protocol 0 or 2: `numpy.core.multiarray`, `copy_reg`,
`__builtin__`, byte strings as STRING / BINSTRING opcodes), `smpl_pkl_bytes` as Python 3 does.
`family_model` builds SMPL+H (52 joints) and SMPL-X (55 joints) models in the smplx / AMASS `.npz`
layout; `write_npz_with_objects` writes their object-array keys the way `np.savez` of a dict does.
"""
import codecs
import io
import pickle
import struct
import sys
import types
import zipfile

import numpy as np
import scipy.sparse

from jsoft.body.toy import toy_body


def _fake_chumpy():
    """Throwaway `chumpy.ch` / `chumpy.ch_ops` modules whose Ch (and the `add` operation) pickle with the
    same state keys as the real ones: a Ch keeps its array under 'x', an operation its operands 'a', 'b'."""
    mod, ops = types.ModuleType("chumpy.ch"), types.ModuleType("chumpy.ch_ops")

    class Ch:
        def __init__(self, x):
            self.x = x

        def __getstate__(self):
            return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": True,
                    "_make_dense": None, "_make_sparse": None}

    class add(Ch):  # noqa: N801 - chumpy's name
        def __init__(self, a, b):
            self.a, self.b = a, b

        def __getstate__(self):
            return {"a": self.a, "b": self.b, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": True}

    Ch.__module__, Ch.__qualname__, add.__module__, add.__qualname__ = "chumpy.ch", "Ch", "chumpy.ch_ops", "add"
    mod.Ch, ops.add = Ch, add
    pkg = types.ModuleType("chumpy")
    pkg.ch, pkg.ch_ops = mod, ops
    return {"chumpy": pkg, "chumpy.ch": mod, "chumpy.ch_ops": ops}, Ch, add


def _with_chumpy(fn):
    """fn(Ch, add) with the fake chumpy modules importable (the pickler looks classes up by name)."""
    mods, ch, add = _fake_chumpy()
    saved = {n: sys.modules.get(n) for n in mods}
    sys.modules.update(mods)
    try:
        return fn(ch, add)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


def smpl_dict(seed=0, dense_regressor=False, chumpy=True):
    """A toy body in SMPL's raw key layout, with a vertex-based joint regressor."""
    b = toy_body(seed, pose_correctives=True)
    v, k = len(b.template), len(b.parents)
    rng = np.random.default_rng(seed)
    reg = np.zeros((k, v))
    for j in range(k):
        near = np.argsort(np.linalg.norm(b.template - b.j_template[j], axis=1))[:6]
        w = rng.uniform(0.5, 1.5, size=6)
        reg[j, near] = w / w.sum()
    parents = np.array(b.parents, np.int64)
    parents[0] = 4294967295
    d = {
        "v_template": b.template.astype(np.float64),
        "f": b.faces.astype(np.uint32),
        "shapedirs": b.shapedirs.astype(np.float64),
        "posedirs": b.posedirs.astype(np.float64),
        "J_regressor": reg if dense_regressor else scipy.sparse.csc_matrix(reg),
        "J_regressor_prior": reg if dense_regressor else scipy.sparse.csc_matrix(reg),
        "kintree_table": np.stack([parents, np.arange(k)]).astype(np.int64),
        "J": reg @ b.template,
        "weights": b.weights.astype(np.float64),
        "weights_prior": b.weights.astype(np.float64),
        "vert_sym_idxs": b.mirror_vertices.astype(np.int64),
        "pose_training_info": {"a": 1},
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    return d, reg


def _as_chumpy(d: dict, ch, add, chumpy_op: bool) -> dict:
    d = dict(d)
    if isinstance(d.get("shapedirs"), np.ndarray):
        x = d["shapedirs"]
        # An operation object: what a file saved from a live chumpy computation holds (x = x/2 + x/2).
        d["shapedirs"] = add(ch(x / 2), ch(x / 2)) if chumpy_op else ch(x)
    return d


def smpl_pkl_bytes(d: dict, protocol: int = 2, chumpy_op: bool = False) -> bytes:
    """d pickled by Python 3 like the official SMPL files: an ndarray shapedirs as a chumpy Ch."""
    return _with_chumpy(lambda ch, add: pickle.dumps(_as_chumpy(d, ch, add, chumpy_op), protocol=protocol))


# Module names as Python 2 with numpy 1.x and scipy < 1.8 wrote them.
_PY2_MODULES = {"numpy._core.multiarray": "numpy.core.multiarray", "scipy.sparse._csc": "scipy.sparse.csc",
                "scipy.sparse._csr": "scipy.sparse.csr", "copyreg": "copy_reg", "builtins": "__builtin__"}


class _Py2Pickler(pickle._Pickler):
    """Writes what Python 2's pickle wrote: str as a byte string (STRING / BINSTRING), Python 2 module names."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_bytes(self, obj, data=None):
        data = obj if data is None else data
        if self.proto == 0:
            self.write(b"S'" + codecs.escape_encode(data)[0] + b"'\n")  # escape_encode escapes quotes too
        elif len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    def save_str(self, obj):  # Python 2's keys and names were byte strings
        self.save_bytes(obj, obj.encode("latin1"))

    dispatch[bytes] = save_bytes
    dispatch[str] = save_str

    def save_global(self, obj, name=None):
        name = name or obj.__qualname__
        module = _PY2_MODULES.get(obj.__module__, obj.__module__)
        self.write(pickle.GLOBAL + module.encode() + b"\n" + name.encode() + b"\n")
        self.memoize(obj)


def py2_pickle_bytes(d: dict, protocol: int = 2, chumpy_op: bool = False) -> bytes:
    """d pickled as Python 2 pickled the official SMPL files (protocol 0 or 2), shapedirs as a chumpy Ch."""
    def dump(ch, add):
        buf = io.BytesIO()
        _Py2Pickler(buf, protocol=protocol).dump(_as_chumpy(d, ch, add, chumpy_op))
        return buf.getvalue()

    return _with_chumpy(dump)


def write_smpl_pkl(path, seed=0, dense_regressor=False, legacy_csc_module=True):
    d, reg = smpl_dict(seed, dense_regressor)
    raw = smpl_pkl_bytes(d)
    if legacy_csc_module and not dense_regressor:
        # Current scipy pickles the class as scipy.sparse._csc; the 2014 files name scipy.sparse.csc.
        assert b"scipy.sparse._csc" in raw
        raw = raw.replace(b"scipy.sparse._csc\ncsc_matrix", b"scipy.sparse.csc\ncsc_matrix")
    with open(path, "wb") as f:
        f.write(raw)
    return d, reg


def write_smpl_npz(path, seed=0):
    d, reg = smpl_dict(seed, dense_regressor=True)
    d = {k: v for k, v in d.items() if k not in ("pose_training_info", "J_regressor_prior")}
    np.savez(path, **d)
    return d, reg


# SMPL's first 22 joints (the body), then the family's extra joints: 15 per hand under each wrist
# (index, middle, pinky, ring, thumb, 3 each, as smplx orders them) and, for SMPL-X, jaw and eyes under the head.
_BODY_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)


def family_parents(family: str) -> tuple:
    parents = list(_BODY_PARENTS) + ([15, 15, 15] if family == "smplx" else [])
    for wrist in (20, 21):
        for _ in range(5):
            base = len(parents)
            parents += [wrist, base, base + 1]
    return tuple(parents)


def family_model(family: str, shape_columns: int, seed: int = 0) -> dict:
    """A small synthetic SMPL+H / SMPL-X model in the smplx `.npz` layout (4 vertices per joint).

    SMPL-X carries the hand PCA, landmark and UV keys of the real files (unused by a body);
    `shape_columns` is 16 for AMASS's SMPL+H, 400 (300 shape + 100 expression) or 20 for SMPL-X.
    """
    rng = np.random.default_rng(seed)
    parents = family_parents(family)
    k = len(parents)
    joints = np.zeros((k, 3))
    for j, p in enumerate(parents[1:], 1):
        joints[j] = joints[p] + rng.uniform(-0.1, 0.1, 3) + np.array([0.0, 0.05, 0.0])
    v = 4 * k
    template = np.repeat(joints, 4, axis=0) + rng.normal(scale=0.02, size=(v, 3))
    owner = np.repeat(np.arange(k), 4)
    weights = np.zeros((v, k))
    weights[np.arange(v), owner] = 0.7
    weights[np.arange(v), [max(parents[j], 0) for j in owner]] += 0.3
    reg = np.zeros((k, v))
    reg[owner, np.arange(v)] = 0.25
    kintree = np.stack([np.array(parents, np.int64), np.arange(k)])
    kintree[0, 0] = 4294967295
    d = {
        "v_template": template, "f": np.concatenate([np.stack([4 * j + np.array([0, 1, 2]), 4 * j + np.array([0, 2, 3])])
                                                     for j in range(k)]).astype(np.uint32),
        "shapedirs": rng.normal(scale=0.01, size=(v, 3, shape_columns)),
        "posedirs": rng.normal(scale=0.001, size=(v, 3, 9 * (k - 1))),
        "J_regressor": reg, "kintree_table": kintree, "weights": weights,
    }
    if family == "smplh":
        d.update({"J": reg @ template, "weights_prior": weights, "bs_style": np.array("lbs"), "bs_type": np.array("lrotmin")})
    else:
        for side in "lr":
            d[f"hands_components{side}"] = rng.normal(size=(45, 45))
            d[f"hands_mean{side}"] = rng.normal(scale=0.1, size=45)
            d[f"hands_coeffs{side}"] = rng.normal(size=(10, 45))
        d.update({"lmk_faces_idx": np.arange(51) % len(d["f"]), "lmk_bary_coords": np.full((51, 3), 1 / 3),
                  "dynamic_lmk_faces_idx": np.zeros((79, 17), np.int64), "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1 / 3),
                  "vt": rng.uniform(size=(v, 2)), "ft": d["f"].astype(np.int64)})
    return d


def family_objects(family: str) -> dict:
    """The object-array keys of the released files: SMPL-X's joint / part tables and its stray
    `allow_pickle`; for SMPL+H a pickled sparse `J_regressor_prior` (an .npz saved from the pickle's dict)."""
    if family == "smplh":
        return {"J_regressor_prior": scipy.sparse.csc_matrix(np.eye(3))}
    names = [f"joint{j}" for j in range(55)]
    return {"joint2num": {n: j for j, n in enumerate(names)}, "part2num": {n: j for j, n in enumerate(names)},
            "allow_pickle": True}


def write_npz_with_objects(path, arrays: dict, objects: dict) -> None:
    """An .npz as `np.savez(path, **d)` writes a dict holding Python objects (each a 0-d object array)."""
    with zipfile.ZipFile(path, "w") as z:
        for key, value in {**arrays, **{k: np.array(o, dtype=object) for k, o in objects.items()}}.items():
            with z.open(key + ".npy", "w") as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=True)


def amass_smplh_arrays(t: int = 12, seed: int = 0, gender=b"female", rate=np.int64(60)) -> dict:
    """An SMPL+H G `*_poses.npz` as AMASS ships it: poses (T, 156), trans (Z up), 16 betas, 8 dmpls,
    gender (bytes in dmpl_sample / DFaust_67), mocap_framerate (int 60 in DFaust_67) and the markers."""
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.2, size=(t, 156))
    poses[:, 0] += np.pi / 2  # standing: SMPL's Y up turned into AMASS's Z up
    trans = np.stack([np.linspace(0, 1, t), np.zeros(t), 0.95 + 0.01 * rng.normal(size=t)], 1)
    return {"poses": poses, "trans": trans, "betas": rng.normal(size=16), "dmpls": rng.normal(scale=0.1, size=(t, 8)),
            "gender": np.array(gender), "mocap_framerate": np.array(rate),
            "marker_data": rng.normal(size=(t, 67, 3)), "marker_labels": np.array([f"m{i}" for i in range(67)])}


def write_stageii(folder, name: str = "walk", t: int = 12, seed: int = 0, gender: str = "female"):
    """A moshpp SMPL-X G sequence `<name>_stageii.npz` beside its subject's `<gender>_stagei.npz`.

    The sequence holds the flat `poses` (T, 165) AND the split keys moshpp writes (root_orient, pose_body,
    pose_hand, pose_jaw, pose_eye), `surface_model_type`, `mocap_frame_rate`, 16 betas, and
    `markers_latent_vids`, a dict (an object array in the archive). Returns the sequence's arrays."""
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.2, size=(t, 165))
    poses[:, 0] += np.pi / 2
    trans = np.stack([np.linspace(0, 1, t), np.zeros(t), 0.95 * np.ones(t)], 1)
    seq = {"poses": poses, "trans": trans, "betas": rng.normal(size=16), "num_betas": np.array(16),
           "root_orient": poses[:, :3], "pose_body": poses[:, 3:66], "pose_jaw": poses[:, 66:69],
           "pose_eye": poses[:, 69:75], "pose_hand": poses[:, 75:165], "gender": np.array(gender),
           "surface_model_type": np.array("smplx"), "mocap_frame_rate": np.array(120.0),
           "mocap_time_length": np.array(t / 120.0), "markers_latent": rng.normal(size=(53, 3)),
           "latent_labels": np.array([f"m{i}" for i in range(53)])}
    objects = {"markers_latent_vids": {f"m{i}": i * 7 for i in range(53)}}
    write_npz_with_objects(f"{folder}/{name}_stageii.npz", seq, objects)
    write_npz_with_objects(f"{folder}/{gender}_stagei.npz",
                           {"betas": seq["betas"], "gender": np.array(gender), "surface_model_type": np.array("smplx"),
                            "markers_latent": seq["markers_latent"]}, objects)
    return seq
