import sys

from remaster_lab.experiments.cli import main

sys.exit(main())
