"""The training recipes (TorchRL, Hydra).

Importing the package sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is set: numba's parallel kernels
and torch share the OpenMP runtime, whose idle threads otherwise spin after every kernel call and
slow torch's updates between env steps by 10-40x on a loaded 2-core machine (recipes.dqn's
CoLight network: 0.25 s vs 0.006 s a forward pass). It must be set before the runtime loads,
i.e. before torch or numba is imported.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
