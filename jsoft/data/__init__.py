"""4D data on disk: Dyna-layout HDF5 sequences, and the per-sequence stores of a run folder."""
from jsoft.data.dyna import DYNA_NAMES, DynaFile, write_dyna
from jsoft.data.store import (
           read_fit,
           read_splits,
           read_truth,
           write_fit,
           write_splits,
           write_truth,
)

__all__ = [
           "DYNA_NAMES",
           "DynaFile",
           "read_fit",
           "read_splits",
           "read_truth",
           "write_dyna",
           "write_fit",
           "write_splits",
           "write_truth",
]
