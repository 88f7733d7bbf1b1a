import sys

from ablations.sweep.cli import main

sys.exit(main())
