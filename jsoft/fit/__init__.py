"""Levenberg-Marquardt fitting of shape and pose to registered 4D meshes, and offset extraction.

SoftSMPL Sec. 4.2: for each mesh S_t of a sequence solve argmin_{beta, theta} ||S - M(beta, theta)|| (Eq. 4),
beta on the first frame(s) and then theta (and the root translation) per frame with beta fixed, and take
the soft-tissue part Delta_t = W^-1(S_t, theta_t) - T - Bp(theta_t) - Bs(beta) (Eq. 3).

    import jsoft.fit as F
    res = F.fit_sequence(body, meshes)          # meshes (T, V, 3) metres, any placement and heading
    res.beta, res.theta, res.trans, res.offsets, res.residual_mm, res.status, res.flagged

The pipeline of `fit_sequence`:
1. Closed-form start (`solve.kabsch_start`): a weighted Kabsch fit of each joint's rigid motion from the
   vertices it skins; local rotations follow down the tree. Global alignment comes with it, so a mesh
   may sit anywhere in space with any heading (upside down too).
2. Shape: LM over (beta, pose, translation) of the first frame (the paper's choice); with
   `shape_frames` > 1, then rounds of poses of all shape frames / beta over all of them.
3. Pose: LM over (pose, translation) per frame with beta fixed, each frame warm-started from a
   constant-velocity extrapolation of the last two solutions inside one `lax.scan` per chunk of frames.
4. Full-mesh residual and offsets (Eq. 3, `jsoft.body.offsets_from_mesh`) with the exact weights.
5. Check: frames whose solve failed, or whose residual is non-finite or far above the sequence median,
   are retried from three other starts; what still fails is flagged (never silently NaN).

Modules, by concern:
- `rig`: the body restricted to the fitted vertices (`Rig`, `make_rig`, `select_vertices`,
  `soft_weights`) and the solves' residuals, with the analytic pose Jacobian (a `jax.custom_jvp`).
- `solve`: the jitted LM solves (shape, beta, poses one by one or in a warm-started scan), the
  rounding-tolerant trust region and the Kabsch start.
- `driver`: `FitOptions`, `FitResult`, `fit_sequence` (with its retries) and `fit_sequences` (several
  sequences over several devices).
- `accuracy`: `synthetic_sequence` of a known truth, `evaluate` against it, `project_out_rig`.

Units: bodies and meshes in metres; inside the solver, micrometres (residuals) and milliradians /
millimetres (unknowns); residuals are reported in mm. What made it fast (~280 ms per frame naive ->
~18 ms on the default body, 2 CPU cores) and the measured strategy choice: docs/measurements/fit.md.
"""
from jsoft.fit.driver import FitOptions, FitResult, check_meshes, fit_sequence, fit_sequences, frame_outputs
from jsoft.fit.accuracy import evaluate, project_out_rig, regions_by_joint, rig_jacobian, synthetic_sequence
from jsoft.fit.rig import Rig, make_rig, select_vertices, soft_weights, subtree_matrix
from jsoft.fit.solve import CONVERGED, FAILED, MAX_STEPS, kabsch_start, kabsch_starts

__all__ = [
    "CONVERGED", "FAILED", "MAX_STEPS", "FitOptions", "FitResult", "Rig", "check_meshes", "evaluate",
    "fit_sequence", "fit_sequences", "frame_outputs", "kabsch_start", "kabsch_starts", "make_rig",
    "project_out_rig", "regions_by_joint", "rig_jacobian", "select_vertices", "soft_weights",
    "subtree_matrix", "synthetic_sequence",
]
