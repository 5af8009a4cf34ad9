"""``python -m bop_toolkit_adapter.run ...`` = ``bop-oneviewall run ...``."""

import sys

from ..cli import main as cli_main
from ..integrity.fast_exit import exit_now

exit_now(cli_main(["run"] + sys.argv[1:]))
