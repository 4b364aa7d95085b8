"""``python -m c2t_env``: the ``c2t`` command line (see :mod:`c2t_env.cli`)."""

import sys

from c2t_env.cli import main

if __name__ == "__main__":
    sys.exit(main())
