"""acch-servo services.

One BLAS thread per process, set before numpy loads: every service is one process per core by
design (actors scale by processes), and OpenBLAS's worker threads spin between the small
matrix products of the codebook search. Measured: an actor used 1.8 cores, 0.8 of them a
spinning BLAS thread, and two actors ran at 1.06x one; with one thread an actor uses 0.9 cores
(the renderer's llvmpipe thread included). An explicit setting in the environment wins.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
