"""The `Body` pytree: everything a parametric body model needs to pose a mesh.

M(beta, theta) = LBS(T + Bs(beta) + Bp(theta) + Delta, J(beta), theta, weights). Joint positions are
stored in their linear form J(beta) = j_template + j_shapedirs @ beta (precomputed from a vertex
regressor when a file has one), so posing never needs a V-sized matmul for joints.
"""
from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

ARRAY_FIELDS = ("template", "faces", "shapedirs", "posedirs", "j_template", "j_shapedirs", "weights")
OPTIONAL_FIELDS = ("mirror_vertices", "mirror_joints", "tpose", "exprdirs", "j_exprdirs")
STATIC_FIELDS = ("parents", "joint_names", "meta")


@dataclasses.dataclass(frozen=True)
class Body:
    """A parametric body model with V vertices, F faces, K joints and B shape components.

    Arrays (float32 unless noted):
      template (V, 3)          rest mesh T at mean shape, metres, Y up, +Z forward
      faces (F, 3) int32       triangles, counter-clockwise seen from outside
      shapedirs (V, 3, B)      shape blend shapes, Bs(beta) = shapedirs @ beta
      posedirs (V, 3, 9(K-1))  pose correctives, Bp(theta) = posedirs @ ravel(R_j - I), j > 0 (zeros allowed)
      j_template (K, 3)        rest joint positions at mean shape
      j_shapedirs (K, 3, B)    joint shape directions, J(beta) = j_template + j_shapedirs @ beta
      weights (V, K)           skinning weights, rows sum to 1
    Optional arrays (None when absent):
      mirror_vertices (V,) int32   index of each vertex's left-right mirror (x -> -x)
      mirror_joints (K,) int32     index of each joint's mirror
      tpose (K, 3)                 local axis-angle rotations that take the rest pose to a T-pose
      exprdirs (V, 3, E)           SMPL-X expression blend shapes, kept apart from the shape ones (zero
                                   expression unless folded in by `with_expression`)
      j_exprdirs (K, 3, E)         their joint directions
    Static (hashable, part of the tree structure):
      parents                  parent index per joint, -1 for the root; parents[j] < j
      joint_names              one name per joint
      meta                     sorted (key, JSON-encoded value) pairs: name, units, licence, ...
    """

    template: Any
    faces: Any
    shapedirs: Any
    posedirs: Any
    j_template: Any
    j_shapedirs: Any
    weights: Any
    mirror_vertices: Any = None
    mirror_joints: Any = None
    tpose: Any = None
    exprdirs: Any = None
    j_exprdirs: Any = None
    parents: tuple[int, ...] = ()
    joint_names: tuple[str, ...] = ()
    meta: tuple[tuple[str, str], ...] = ()

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_expressions(self) -> int:
        return 0 if self.exprdirs is None else int(self.exprdirs.shape[-1])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[-1])

    @property
    def info(self) -> dict:
        """The metadata as a plain dict."""
        return {k: json.loads(v) for k, v in self.meta}

    def replace(self, **changes) -> "Body":
        if "meta" in changes and isinstance(changes["meta"], dict):
            changes["meta"] = make_meta(changes["meta"])
        return dataclasses.replace(self, **changes)

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"body has no joint {name!r}; joints are {', '.join(self.joint_names)}") from None

    def with_betas(self, n: int) -> "Body":
        """The same body keeping only the first n shape components."""
        return self.replace(shapedirs=self.shapedirs[..., :n], j_shapedirs=self.j_shapedirs[..., :n])


def with_expression(body: Body, expression) -> Body:
    """The body with an SMPL-X expression psi (E,) folded into its template and joints (pure, jit-able):
    T' = T + exprdirs @ psi, J' = J + j_exprdirs @ psi, so `skin` / `unskin` pose that face unchanged."""
    if body.exprdirs is None:
        raise ValueError("this body has no expression blend shapes (only SMPL-X models do)")
    return body.replace(template=body.template + jnp.einsum("vce,e->vc", body.exprdirs, expression),
                        j_template=body.j_template + jnp.einsum("kce,e->kc", body.j_exprdirs, expression))


def make_meta(info: dict) -> tuple[tuple[str, str], ...]:
    """A dict of JSON-able values -> the hashable `Body.meta` form."""
    return tuple(sorted((str(k), json.dumps(v, sort_keys=True)) for k, v in info.items()))


jax.tree_util.register_dataclass(
    Body, data_fields=list(ARRAY_FIELDS + OPTIONAL_FIELDS), meta_fields=list(STATIC_FIELDS)
)


def kinematic_levels(parents: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """Group joints by depth in the tree: level 0 is the root, level d holds joints whose parent is in d-1.

    Forward kinematics then composes one whole level per step (a few batched matmuls) instead of one
    joint at a time.
    """
    depth: list[int] = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"joint {j} has parent {p}: parents must come before their children")
        depth.append(0 if p < 0 else depth[p] + 1)
    return tuple(tuple(j for j in range(len(parents)) if depth[j] == d) for d in range(max(depth) + 1))


def to_numpy(body: Body) -> Body:
    """A copy of the body with every array as a NumPy array (for saving and for host-side checks)."""
    return jax.tree_util.tree_map(np.asarray, body)


# Name pairs: prefixes / infixes that mark a side, tried in order.
_SIDE_PATTERNS = (("Left", "Right"), ("left", "right"), ("LEFT", "RIGHT"), ("L_", "R_"), ("l_", "r_"), ("_l", "_r"), ("_L", "_R"))


def mirror_joint_map(joint_names) -> np.ndarray:
    """(K,) int32 index of each joint's mirror found from names (Left<->Right, left_<->right_, L<->R
    before a capital as in CMU's LHipJoint / RThumb); joints without a counterpart map to themselves."""
    names = list(joint_names)
    index = {n: i for i, n in enumerate(names)}
    out = np.arange(len(names), dtype=np.int32)
    for i, n in enumerate(names):
        cands = []
        for a, b in _SIDE_PATTERNS:
            if a in n:
                cands.append(n.replace(a, b, 1))
            if b in n:
                cands.append(n.replace(b, a, 1))
        m = re.fullmatch(r"([LR])([A-Z].*)", n)
        if m:
            cands.append(("R" if m.group(1) == "L" else "L") + m.group(2))
        for c in cands:
            if c in index and c != n:
                out[i] = index[c]
                break
    return out
