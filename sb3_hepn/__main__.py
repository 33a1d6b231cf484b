import sys

from sb3_hepn.run.cli import main

sys.exit(main())
