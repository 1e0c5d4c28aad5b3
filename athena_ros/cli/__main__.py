"""``python -m athena_ros.cli VERB ...``: the ``athena-ros`` command (torchrun's ranks use it)."""

import sys

from athena_ros.cli import main

sys.exit(main())
