"""Mesh geometry: the fast face-normal backward pass against plain autodiff, volume and normals by hand."""
import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import geometry
from jsoft.body.toy import toy_body


def _plain_normals(v, faces):
    """Unit face normals by plain indexing (what autodiff differentiates without the custom VJP)."""
    v0 = v[..., faces[:, 0], :]
    n = jnp.cross(v[..., faces[:, 1], :] - v0, v[..., faces[:, 2], :] - v0)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def test_fast_normals_match_plain_autodiff():
    body = toy_body()
    faces = np.asarray(body.faces)
    rng = np.random.default_rng(0)
    verts = np.asarray(body.template)[None] + 0.003 * rng.standard_normal((2, 3) + body.template.shape)
    verts = jnp.asarray(verts, jnp.float32)  # (2, 3, V, 3): two leading batch dimensions
    weights = jnp.asarray(rng.standard_normal((2, 3, len(faces), 3)), jnp.float32)

    def fast(v):
        return jnp.sum(jnp.sin(geometry.face_normals(v, faces)) * weights)

    def plain(v):
        return jnp.sum(jnp.sin(_plain_normals(v, faces)) * weights)

    np.testing.assert_allclose(geometry.face_normals(verts, faces), _plain_normals(verts, faces), atol=1e-6)
    g_fast, g_plain = jax.jit(jax.grad(fast))(verts), jax.jit(jax.grad(plain))(verts)
    scale = float(jnp.max(jnp.abs(g_plain)))
    np.testing.assert_allclose(g_fast, g_plain, atol=2e-5 * scale)
    # faces traced under jit take the plain path: the same numbers
    g_traced = jax.jit(jax.grad(lambda v, f: jnp.sum(jnp.sin(geometry.face_normals(v, f)) * weights)))(
        verts, jnp.asarray(faces))
    np.testing.assert_allclose(g_traced, g_plain, atol=2e-5 * scale)


def test_degenerate_face_has_zero_normal_and_finite_gradient():
    tri = jnp.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], jnp.float32)
    faces = np.array([[0, 1, 2], [0, 2, 1], [0, 1, 3]])
    np.testing.assert_allclose(geometry.face_normals(tri, faces), [[0, 0, 1], [0, 0, -1], [0, 0, 0]], atol=1e-7)
    g = jax.grad(lambda v: jnp.sum(geometry.face_normals(v, faces)))(tri)
    assert np.all(np.isfinite(np.asarray(g)))


def test_volume_and_vertex_normals_of_a_cube():
    import trimesh

    cube = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    v, f = jnp.asarray(cube.vertices, jnp.float32), np.asarray(cube.faces)
    np.testing.assert_allclose(float(geometry.volume(v, f)), 6.0, rtol=1e-6)
    n = np.asarray(geometry.vertex_normals(v, f))
    # each cube corner's normal points outwards, away from the centre
    assert np.all(np.sum(n * np.asarray(cube.vertices), axis=-1) > 0)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
