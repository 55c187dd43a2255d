"""``python -m mentalsim_trainer``: what ``mentalsim trainer`` and ``mentalsim up`` run."""

import sys

from mentalsim_trainer.service import main

sys.exit(main())
