"""``python -m torch_gtddp COMMAND``: the command line (`torch_gtddp.cli`) as a module entry point."""

import sys

from torch_gtddp.cli import main

sys.exit(main())
