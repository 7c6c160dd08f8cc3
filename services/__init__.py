"""acch-servo services.

One BLAS thread per process, set before numpy loads: every service is one process per core by
design (actors scale by processes), and a BLAS worker thread spinning between the codebook
search's small matrix products costs a core (docs/system.md, "Actors"). A setting in the environment
wins.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
