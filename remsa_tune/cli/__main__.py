"""``python -m remsa_tune.cli``: the same program as ``remsa-tune``."""

import sys

from . import main

if __name__ == "__main__":  # not when a tool imports every module (pkgutil.walk_packages)
    sys.exit(main())
