"""``python -m stagehil_mdt69x``: the simulated MDT69xB on a pseudo-terminal (what
``stagehil sim-amplifier`` runs); ``--help`` lists its options."""

import sys

from stagehil_mdt69x.simulator import main

sys.exit(main())
