import sys

from sb3_hepn.cli import main

sys.exit(main())
