"""The training recipes (TorchRL, Hydra).

``c2t_env`` is imported first, before any recipe imports torch: it sets the OpenMP wait policy
(see ``c2t_env/__init__.py``).
"""

import c2t_env  # noqa: F401
