"""``python -m sb3_hepn``: the command line (:mod:`sb3_hepn.run.cli`)."""

import sys

try:  # Ctrl-C while the interpreter imports torch ends quietly too
    from sb3_hepn.run.cli import main
except KeyboardInterrupt:
    sys.exit(130)

sys.exit(main())
