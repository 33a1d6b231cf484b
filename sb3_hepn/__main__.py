"""``python -m sb3_hepn``: the command line (:mod:`sb3_hepn.run.cli`)."""

import signal
import sys

# Ctrl-C while the interpreter imports torch ends quietly too. It is held until the imports end:
# a KeyboardInterrupt raised inside torch's native start-up (pybind11) aborts the interpreter.
# A SIGINT inherited as ignored (a background job of a script) stays ignored throughout.
held: list[int] = []
previous = signal.getsignal(signal.SIGINT)
if previous is not signal.SIG_IGN:
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
try:
    from sb3_hepn.run.cli import main
finally:
    signal.signal(signal.SIGINT, previous)
if held:
    sys.exit(130)

sys.exit(main())
