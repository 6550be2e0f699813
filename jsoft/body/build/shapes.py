"""The shape space: MakeHuman 1.1 macro rules for sampled adult phenotypes, and the PCA that turns the
sampled bodies into whitened components with beta[0] ~ stature and beta[1] ~ -(volume / stature^2)."""
from __future__ import annotations

import re

import numpy as np

# Target families used for adult macro shapes (file names spell the factors they are weighted by).
TARGET_FAMILY = re.compile(
    r"^targets/(macrodetails/(universal-|african-|asian-|caucasian-|height/|proportions/)|breast/female-)"
)


def sample_phenotypes(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Random adult macro settings, each (n,) in [0, 1]; `stature` (m) is the height to aim for.

    Both sexes in equal numbers (gender close to 0 or 1), ages about 23-77 years, muscle and weight
    across most of their range, a random race mix, and breast settings that only female bodies use.
    """
    male = rng.permutation(np.arange(n) % 2 == 1)
    gender = np.where(male, 1.0 - rng.uniform(0.0, 0.1, n), rng.uniform(0.0, 0.1, n))
    race = rng.dirichlet(np.ones(3), n)
    # Adult statures (m), roughly those of European/American adults.
    stature = np.where(male, rng.normal(1.76, 0.075, n), rng.normal(1.63, 0.07, n))
    return {
        "gender": gender,
        "age": rng.uniform(0.45, 0.9, n),
        "muscle": rng.uniform(0.15, 0.85, n),
        "weight": rng.uniform(0.1, 0.9, n),
        "proportions": rng.uniform(0.3, 1.0, n),
        "cupsize": rng.uniform(0.2, 0.8, n),
        "firmness": rng.uniform(0.2, 0.8, n),
        "african": race[:, 0], "asian": race[:, 1], "caucasian": race[:, 2],
        "height": np.full(n, 0.5),
        "stature": stature,
    }


def _three_way(x: np.ndarray, low: str, mid: str, high: str) -> dict[str, np.ndarray]:
    hi = np.maximum(0.0, 2 * x - 1)
    lo = np.maximum(0.0, 1 - 2 * x)
    return {low: lo, mid: 1 - hi - lo, high: hi}


def macro_factors(ph: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Factor values (n,) by the names that target files combine (e.g. 'female', 'maxweight')."""
    a = ph["age"]
    young_lo = np.maximum(0.0, 3.2 * (a - 0.1875))
    f = {
        "female": 1 - ph["gender"], "male": ph["gender"],
        "baby": np.where(a < 0.5, np.maximum(0.0, 1 - 5.333 * a), 0.0),
        "child": np.where(a < 0.5, np.maximum(0.0, np.minimum(1.0, 5.333 * a) - young_lo), 0.0),
        "young": np.where(a < 0.5, young_lo, 1 - (2 * a - 1)),
        "old": np.where(a < 0.5, 0.0, 2 * a - 1),
        "african": ph["african"], "asian": ph["asian"], "caucasian": ph["caucasian"],
    }
    f.update(_three_way(ph["muscle"], "minmuscle", "averagemuscle", "maxmuscle"))
    f.update(_three_way(ph["weight"], "minweight", "averageweight", "maxweight"))
    f.update(_three_way(ph["height"], "minheight", "averageheight", "maxheight"))
    f.update(_three_way(ph["proportions"], "uncommonproportions", "averageproportions", "idealproportions"))
    f.update(_three_way(ph["cupsize"], "mincup", "averagecup", "maxcup"))
    f.update(_three_way(ph["firmness"], "minfirmness", "averagefirmness", "maxfirmness"))
    return f


def target_factors(name: str) -> list[str]:
    """The factor names a target file is weighted by, e.g. 'height/female-young-...-maxheight'."""
    stem = name.rsplit("/", 1)[-1].replace(".target.gz", "")
    return [p for p in stem.split("-") if p != "universal"]


def target_weights(names: list[str], factors: dict[str, np.ndarray]) -> np.ndarray:
    """(n, T) weight of each target for each body: the product of its factors."""
    n = len(next(iter(factors.values())))
    w = np.ones((n, len(names)))
    for t, name in enumerate(names):
        for p in target_factors(name):
            w[:, t] *= factors[p]
    return w


def householder(u: np.ndarray) -> np.ndarray:
    """Symmetric orthogonal H (n, n) with H e_0 = u, for a unit vector u (n,)."""
    e = np.zeros_like(u)
    e[0] = 1.0
    v = e - u
    if np.linalg.norm(v) < 1e-12:
        return np.eye(len(u))
    return np.eye(len(u)) - 2.0 * np.outer(v, v) / np.dot(v, v)


def shape_space(x: np.ndarray, fat: np.ndarray, stature: np.ndarray, n_components: int):
    """PCA of bodies with beta[0] ~ stature and beta[1] ~ -fat.

    x (n, D) flattened bodies; fat, stature (n,). Returns (mean (D,), dirs (D, B), variance ratio (B,)):
    x ~ mean + dirs @ beta with beta ~ N(0, I) over the sample.
    """
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    sigma = s / np.sqrt(len(x) - 1)
    ratio = (s ** 2 / np.sum(s ** 2))[:n_components]
    dirs = (vt[:n_components] * sigma[:n_components, None]).T  # whitened directions (D, B)
    # Deterministic signs: beta[0] grows with stature; others point their largest entry positive.
    beta = (x - mean) @ vt[:n_components].T / sigma[:n_components]
    signs = np.sign(dirs[np.argmax(np.abs(dirs), axis=0), np.arange(n_components)])
    signs[0] = np.sign(np.corrcoef(beta[:, 0], stature)[0, 1])
    dirs, beta = dirs * signs, beta * signs
    # Reflect components 2..B so the first of them is the best linear predictor of -fat.
    c = beta[:, 1:].T @ (-(fat - fat.mean())) / (len(x) - 1)
    h = householder(c / np.linalg.norm(c))
    dirs[:, 1:] = dirs[:, 1:] @ h
    return mean, dirs, ratio


def project(x: np.ndarray, mean: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Least-squares beta (n, B) of bodies x (n, D) in the shape space."""
    return np.linalg.lstsq(dirs, (x - mean).T, rcond=None)[0].T


def symmetrize(v: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Average a shape (..., V, 3) with its mirror image: exactly symmetric under the mirror map."""
    return 0.5 * (v + v[..., mirror, :] * np.array([-1.0, 1.0, 1.0]))
