"""Soft-tissue simulation: per-vertex region parameters, the tethered-membrane simulator, validation.

    from jsoft.sim import Simulator, SimConfig, Job, simulate, paint, tissue, benchmark
"""
from jsoft.sim.benchmark import benchmark, synthetic_motion
from jsoft.sim.regions import (
    REGION_NAMES,
    REGIONS,
    Regions,
    TissueParams,
    fatness,
    paint,
    population_stats,
    tissue,
    uniform_tissue,
)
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

__all__ = [
    "REGIONS",
    "REGION_NAMES",
    "Chunk",
    "Done",
    "Job",
    "Regions",
    "SimConfig",
    "SimResult",
    "Simulator",
    "TissueParams",
    "benchmark",
    "choose_substeps",
    "fatness",
    "paint",
    "population_stats",
    "simulate",
    "synthetic_motion",
    "tissue",
    "uniform_tissue",
]
