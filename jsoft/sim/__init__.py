"""Soft-tissue simulation: per-vertex tissue parameters, the tethered-membrane simulator, signal metrics.

    from jsoft.sim import Simulator, SimConfig, Job, simulate, benchmark
    from jsoft.sim.tissue import tissue        # per-vertex parameters of a shape

The regions the tissue parameters are painted on belong to the body: `jsoft.body.regions`.
"""
from jsoft.sim.benchmark import benchmark, synthetic_motion
from jsoft.sim.simulator import (
    Chunk,
    Done,
    Job,
    SimConfig,
    SimResult,
    Simulator,
    choose_substeps,
    simulate,
)
from jsoft.sim.tissue import REGIONS, TissueParams, uniform_tissue

__all__ = [
    "REGIONS",
    "Chunk",
    "Done",
    "Job",
    "SimConfig",
    "SimResult",
    "Simulator",
    "TissueParams",
    "benchmark",
    "choose_substeps",
    "simulate",
    "synthetic_motion",
    "uniform_tissue",
]
