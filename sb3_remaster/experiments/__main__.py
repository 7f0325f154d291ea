import sys

from sb3_remaster.experiments.cli import main

sys.exit(main())
