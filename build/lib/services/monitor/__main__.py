"""``python -m services.monitor``: the same as ``acch-servo monitor``."""
import sys

from services.cli import main

sys.exit(main(["monitor", *sys.argv[1:]]))
