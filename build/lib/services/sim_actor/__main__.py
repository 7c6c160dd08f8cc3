"""``python -m services.sim_actor``: the same as ``acch-servo actor``."""
import sys

from services.cli import main

sys.exit(main(["actor", *sys.argv[1:]]))
