import sys

from services.monitor.service import main

sys.exit(main())
