"""Volumetric soft tissue: a tetrahedral flesh layer under the skin, simulated by Projective Dynamics.

    from jsoft.sim.volume import VolumeSimulator, VolumeConfig
    sim = VolumeSimulator(body, VolumeConfig(), batch=8)
    for event in sim.stream(jobs): ...     # the surface model's Job / Chunk / Done protocol

`tets` builds the layer per body shape, `flesh` its material, settings and solver arrays, `pd` is the
solver, `contact` the body-body contact, `simulate` the batched scan (docs/measurements/volume.md).
"""
from jsoft.sim.volume.flesh import VolumeConfig
from jsoft.sim.volume.simulate import VolumeSimulator

__all__ = ["VolumeConfig", "VolumeSimulator"]
