import sys

from services.sim_actor.actor import main

sys.exit(main())
