"""``python -m dronelib.study``: the pipeline's command line (``dronelib.study.pipeline``)."""

import sys

from dronelib.study.pipeline import main

sys.exit(main())
