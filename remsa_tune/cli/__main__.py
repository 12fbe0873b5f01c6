"""``python -m remsa_tune.cli``: the same program as ``remsa-tune``."""

import sys

from .. import _early
from . import main

if __name__ == "__main__":  # not when a tool imports every module (pkgutil.walk_packages)
    _early.install()  # Ctrl-C kept from here on, whatever started the program (argv[0] may not say)
    sys.exit(main())
