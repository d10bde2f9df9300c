"""hild: hardware-in-the-loop controller daemon for electro-hydraulic servo actuators."""

import os

# The control process must carry no busy threads beside its loop (they take the GIL and a CPU): OpenBLAS starts
# worker threads at import that spin after each call. hild's matrix work is on matrices of a few rows.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
