"""Soft-tissue simulation: per-vertex tissue parameters, the tethered-membrane simulator, signal metrics.

    from jsoft.sim import Simulator, SimConfig, Job, simulate
    from jsoft.sim.tissue import tissue        # per-vertex parameters of a shape

The regions the tissue parameters are painted on belong to the body (`jsoft.body.regions`); the signal
metrics are `jsoft.sim.signals`, the controlled checks `jsoft.sim.checks`, the speed benchmark
`jsoft.bench.sim`.
"""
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
    "choose_substeps",
    "simulate",
    "uniform_tissue",
]
