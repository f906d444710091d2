"""Settings for every test process."""

import os

# One BLAS thread per test process: the estimators' matrices are small, so OpenBLAS's threads spin
# more than they help (a reconstruction took 99 s of CPU with two threads, 56 s with one, in about
# the same wall time), and with one pytest-xdist worker per core they contend for the cores.
# Set before numpy is first imported, which reads them once; a value set by the caller is kept.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
