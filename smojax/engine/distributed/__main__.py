"""`python -m smojax.engine.distributed selftest …` (smojax/engine/distributed/selftest.py)."""
import sys

from smojax.engine.distributed.selftest import main

sys.exit(main())
