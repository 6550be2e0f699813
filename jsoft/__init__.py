"""jsoft: learned soft-tissue dynamics for parametric human bodies, in JAX (after SoftSMPL, EG 2020).

The public surface:
    jsoft.descriptor(params, theta, trans, fps) -> gamma      motion descriptor
    jsoft.apply(params, gamma, beta) -> offsets               GRU regressor + soft-tissue decoder
    jsoft.step(params, state, gamma_t, beta) -> (state, offsets_t)   streaming form (state: jsoft.init_state)
    jsoft.stream_step(params, carry, theta_t, trans_t, beta) -> (carry, offsets_t)   streaming from poses
                                                              (carry: jsoft.stream_init; causal descriptor)
    jsoft.compile_stream(params) -> frame(carry, theta_t, trans_t, beta)   the same, weights compiled in
    jsoft.animate(params, body, beta, theta, trans, fps) -> posed vertices with soft tissue
    jsoft.save(path, params, meta) / jsoft.load(path) -> (params, meta)
    jsoft.pretrained() -> (params, meta)                     the trained default model shipped in the package
    jsoft.num_betas(params), jsoft.num_vertices(params)      sizes the model reads and returns
and the packages jsoft.body (body models), jsoft.motion, jsoft.sim, jsoft.fit, jsoft.models.
"""
from jsoft import body, errors, motion
from jsoft.api import (animate, apply, descriptor, for_inference, init_state, load, num_betas, num_vertices, save,
                       step, stream_init, stream_step, compile_stream)
from jsoft.shipped import pretrained

__version__ = "0.1.0"
__all__ = ["body", "errors", "motion", "descriptor", "apply", "step", "init_state", "stream_step", "stream_init",
           "compile_stream", "animate", "for_inference", "save", "load", "num_betas", "num_vertices", "pretrained"]
