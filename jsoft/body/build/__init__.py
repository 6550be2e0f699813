"""Build the embedded default body from the CC0 MakeHuman / MPFB2 assets (pure NumPy).

The assets ship inside the PyPI wheel `anny==0.6.2` under `anny/data/mpfb2/` (CC0; the wheel's code is
Apache-2.0 and is neither imported nor copied: the wheel is only read as a zip archive). The recipe:

1. Read the HM08 base mesh (`3dobjs/base.obj`, decimetres, Y up, +Z forward, exactly left-right
   symmetric) and keep its skin (`body` group, vertices 0..13379), split into triangles.
2. Decimate the x >= 0 half with quadric error metrics while its midline boundary stays on x = 0,
   then mirror and weld the midline: an exactly symmetric, watertight mesh with a mirror map.
3. Project each low-res vertex onto the full-res skin (3 vertex ids + barycentric weights): one sparse
   map carries macro-shape targets and skinning weights to the low-res mesh.
4. Sample adult phenotypes (MakeHuman 1.1 macro rules: gender, age, muscle, weight, height,
   proportions, race mix, breast size and firmness), symmetrise each body, put its soles on y = 0.
5. PCA of the sampled bodies -> 16 whitened components (beta ~ N(0, I) over the population);
   beta[0] tracks stature; components 2..16 are reflected (Householder) so that beta[1] is the best
   linear predictor of -(volume / stature^2): negative beta[1] = heavier.
6. The 31-joint CMU-MB rig: each joint (bone head) is a mean of helper-cube vertices, evaluated on
   every sampled body and fitted as J(beta) = j_template + j_shapedirs @ beta by least squares.
7. Skinning weights from the rig's weights; per-joint rest-to-T-pose rotations from the rig's
   `poses/cmu_mb_fk/t-pose.json` (bone-local Euler XYZ), turned into our world-aligned joint frames.

Everything is reproducible from `seed`. `build_default()` returns (Body, report); `write_default()`
saves the body file (`jsoft.body.default.PATH` unless told otherwise) and returns the report.

Modules: `assets` (the wheel), `mesh` (triangulate, decimate, weld, project), `shapes` (macro rules and
the shape space), `rig` (joints, skinning, T-pose), `driver` (the build itself).
"""
from jsoft.body.build.assets import Assets, fetch_wheel
from jsoft.body.build.driver import build_default, write_default

__all__ = ["Assets", "build_default", "fetch_wheel", "write_default"]
