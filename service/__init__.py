"""The policy-gradient service.

Its numpy work is many small matrix products (a batch's decisions and gradients, on the event loop
or in a job's epoch), on machines of a few cores shared with the database and the other processes.
OpenBLAS's threads, one per core by default, spin for cores those hold: measured on a loaded
2-core machine, a (16 x 1,000) @ (1,000 x 100) product took 2.0 ms and 0.82 ms of CPU with them,
0.30 ms and 0.11 ms on one thread (issue 24; bench/evaluation_engine.py saw the same). So the
service's processes use one BLAS thread unless the environment says otherwise; this must happen
before numpy is first imported, which is why it is here.
"""

import os

for _variable in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
