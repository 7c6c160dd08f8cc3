"""``python -m services.router``: the same as ``acch-servo router``."""
import sys

from services.cli import main

sys.exit(main(["router", *sys.argv[1:]]))
