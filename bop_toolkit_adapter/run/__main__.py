"""``python -m bop_toolkit_adapter.run ...`` = ``bop-oneviewall run ...``."""

import sys

from ..cli import main as cli_main

raise SystemExit(cli_main(["run"] + sys.argv[1:]))
