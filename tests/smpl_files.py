"""Writers of synthetic SMPL model files in the real layouts (no licensed data).

The `.pkl` writer reproduces what the official files hold: a Python-2-compatible protocol-2 pickle of a
dict with the 14 SMPL keys, `shapedirs` as a chumpy `Ch` object (module `chumpy.ch`, state {'x': array,
...}), `J_regressor` as a scipy.sparse csc matrix pickled under module `scipy.sparse.csc`, and
kintree_table[0, 0] = 4294967295.
"""
import pickle
import sys
import types

import numpy as np
import scipy.sparse

from jsoft.body.toy import toy_body


def _fake_chumpy():
    """A throwaway `chumpy.ch` module whose Ch pickles with the same state keys as the real one."""
    mod = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

        def __getstate__(self):
            return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": True,
                    "_make_dense": None, "_make_sparse": None}

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    mod.Ch = Ch
    pkg = types.ModuleType("chumpy")
    pkg.ch = mod
    return pkg, mod, Ch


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


def smpl_pkl_bytes(d: dict) -> bytes:
    """d pickled like the official SMPL files: protocol 2, an ndarray shapedirs as a chumpy Ch."""
    pkg, mod, ch = _fake_chumpy()
    saved = {n: sys.modules.get(n) for n in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        d = dict(d)
        if isinstance(d.get("shapedirs"), np.ndarray):
            d["shapedirs"] = ch(d["shapedirs"])
        return pickle.dumps(d, protocol=2)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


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
