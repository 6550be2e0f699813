"""A linear PCA subspace as plain dict params (the baseline of Table 1 and the AE's initialisation).

params = {"mean": (D,), "components": (L, D) orthonormal rows, largest variance first,
          "variance": (L,) variance of the data along each component, "total_variance": () }

`fit` picks the cheaper exact method or a randomized range finder for the sizes at hand:
- "gram": eigh of the smaller of the covariance (D x D) and the Gram matrix (N x N); exact, for
  min(N, D) up to a few thousand.
- "svd": thin SVD of the centred data; exact, the reference method (slowest, most accurate).
- "randomized": Halko, Martinsson and Tropp (2011), Alg. 4.4: a few passes of power iteration on
  an (L + oversample)-column sketch. For N ~ 50k frames, D ~ 10k coordinates and L ~ 100 it is
  O(N D L) per pass instead of O(N D^2) for the covariance, and never forms the centred data
  (the mean is subtracted implicitly inside the products).
Component signs are fixed (largest-magnitude coordinate positive) so every method and run gives
the same basis.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from jsoft.errors import ConfigError

Array = jax.Array
_METHODS = ("auto", "gram", "svd", "randomized")
_EXACT_MAX = 4096  # above this min(N, D), "auto" switches to the randomized method


def _fix_signs(components: Array) -> Array:
    """Flip each row so that its largest-magnitude entry is positive. (L, D) -> (L, D)."""
    idx = jnp.argmax(jnp.abs(components), axis=1)
    sign = jnp.sign(components[jnp.arange(components.shape[0]), idx])
    return components * jnp.where(sign == 0, 1.0, sign)[:, None]


def _fit_svd(x: Array, mean: Array, dim: int) -> tuple[Array, Array]:
    _, s, vt = jnp.linalg.svd(x - mean, full_matrices=False)
    return vt[:dim], s[:dim] ** 2


def _fit_gram(x: Array, mean: Array, dim: int) -> tuple[Array, Array]:
    xc = x - mean
    n, d = xc.shape
    if d <= n:
        w, v = jnp.linalg.eigh(xc.T @ xc)  # ascending
        return v[:, ::-1][:, :dim].T, jnp.maximum(w[::-1][:dim], 0.0)
    w, u = jnp.linalg.eigh(xc @ xc.T)
    w, u = jnp.maximum(w[::-1][:dim], 0.0), u[:, ::-1][:, :dim]
    comps = u.T @ xc  # rows have norm sqrt(w): the right singular vectors times s
    comps = comps / jnp.maximum(jnp.linalg.norm(comps, axis=1, keepdims=True), 1e-30)
    return comps, w


def _fit_randomized(x: Array, mean: Array, key: Array, dim: int, oversample: int,
                    power_iters: int) -> tuple[Array, Array]:
    n, d = x.shape
    k = min(dim + oversample, n, d)
    ones = jnp.ones((n, 1), x.dtype)

    def xc_times(m):  # (x - mean) @ m without forming x - mean: (D, k) -> (N, k)
        return x @ m - ones @ (mean @ m)[None]

    def xct_times(q):  # (x - mean).T @ q: (N, k) -> (D, k)
        return x.T @ q - mean[:, None] @ jnp.sum(q, axis=0, keepdims=True)

    q, _ = jnp.linalg.qr(xc_times(jax.random.normal(key, (d, k), x.dtype)))
    for _ in range(power_iters):  # re-orthonormalise between passes so small directions survive float32
        z, _ = jnp.linalg.qr(xct_times(q))
        q, _ = jnp.linalg.qr(xc_times(z))
    b = xct_times(q).T  # (k, D) = q.T (x - mean)
    _, s, vt = jnp.linalg.svd(b, full_matrices=False)
    return vt[:dim], s[:dim] ** 2


@partial(jax.jit, static_argnames=("dim", "method", "oversample", "power_iters"))
def _fit(x: Array, key: Array, dim: int, method: str, oversample: int, power_iters: int) -> dict:
    """One compiled call per (shape, dim, method): the whole fit, sign fix and statistics included."""
    n = x.shape[0]
    mean = jnp.mean(x, axis=0)
    if method == "svd":
        comps, s2 = _fit_svd(x, mean, dim)
    elif method == "gram":
        comps, s2 = _fit_gram(x, mean, dim)
    else:
        comps, s2 = _fit_randomized(x, mean, key, dim, oversample, power_iters)
    total = jnp.sum(jnp.square(x - mean)) / (n - 1)
    return {"mean": mean, "components": _fix_signs(comps), "variance": s2 / (n - 1), "total_variance": total}


def fit(data: Array, dim: int, *, method: str = "auto", key: Array | None = None, oversample: int | None = None,
        power_iters: int = 4) -> dict:
    """Fit an L = `dim` component PCA to data (N, D) (float32); see the module docstring.

    key: the randomized method's sketch (default `jax.random.key(0)`, so results are reproducible).
    oversample: extra sketch columns of the randomized method (default max(10, dim // 2)). On a
        slowly decaying spectrum (N 5000, D 10200, L 100) 10 extra columns left the variance of the
        last component 4% low, dim // 2 within 3e-4 (the captured total variance within 1e-5 either way).
    """
    x = jnp.asarray(data, jnp.float32)
    if x.ndim != 2:
        raise ConfigError(None, f"PCA data has shape {tuple(x.shape)}", "(N samples, D features)")
    n, d = x.shape
    if not 1 <= dim <= min(n - 1, d):
        raise ConfigError(None, f"PCA dimension {dim} for {n} samples of {d} features",
                          f"1 <= dim <= min(N - 1, D) = {min(n - 1, d)}")
    if method not in _METHODS:
        raise ConfigError(None, f"unknown PCA method {method!r}", "one of " + ", ".join(_METHODS))
    if method == "auto":
        method = "gram" if min(n, d) <= _EXACT_MAX else "randomized"
    key = jax.random.key(0) if key is None else key
    oversample = max(10, dim // 2) if oversample is None else oversample
    return _fit(x, key, dim, method, oversample, power_iters)


def dim(params: dict) -> int:
    """L, the number of components."""
    return params["components"].shape[0]


def truncate(params: dict, dim: int) -> dict:
    """The first `dim` components of a PCA (what fitting with `dim` components would give)."""
    if not 1 <= dim <= params["components"].shape[0]:
        raise ConfigError(None, f"cannot truncate a {params['components'].shape[0]}-component PCA to {dim}",
                          f"1 <= dim <= {params['components'].shape[0]}")
    return {**params, "components": params["components"][:dim], "variance": params["variance"][:dim]}


def encode(params: dict, x: Array) -> Array:
    """x (..., D) -> coefficients (..., L) = (x - mean) @ components.T."""
    return (x - params["mean"]) @ params["components"].T


def decode(params: dict, z: Array) -> Array:
    """Coefficients z (..., L) -> (..., D) = z @ components + mean."""
    return z @ params["components"] + params["mean"]


def reconstruct(params: dict, x: Array) -> Array:
    """Orthogonal projection of x (..., D) onto the affine subspace: decode(encode(x))."""
    return decode(params, encode(params, x))


def explained_variance_ratio(params: dict) -> Array:
    """(L,) fraction of the total variance that each component explains."""
    return params["variance"] / params["total_variance"]
