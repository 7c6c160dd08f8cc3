"""``python -m services.learner``: the same as ``acch-servo learner``."""
import sys

from services.cli import main

sys.exit(main(["learner", *sys.argv[1:]]))
