"""``python -m services.sim``: publish the field simulator's ground truth on the sim/truth key."""

import sys

from services.sim.service import SimSettings, main
from shared.service import run_main

if __name__ == "__main__":
    sys.exit(run_main("sim", SimSettings, main, description=__doc__))
