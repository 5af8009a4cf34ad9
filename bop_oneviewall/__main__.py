"""``python -m bop_oneviewall`` is the same as the ``bop-oneviewall`` command."""
from bop_toolkit_adapter.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
