"""``python -m bop_oneviewall`` is the same as the ``bop-oneviewall`` command.

That command (run, check, evaluate, make-mini, train, ...) lives in the BOP adapter,
:mod:`bop_toolkit_adapter.cli`. This entry point hands over to it lazily, at run time: it is the
only place of the core that names the adapter, and no method module imports it (so
``import bop_oneviewall`` and every core module work without the adapter; tests/core/test_layering.py
allows exactly this one import).
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """Run the ``bop-oneviewall`` command line with ``argv`` (None = sys.argv[1:])."""
    from bop_toolkit_adapter.cli import main as adapter_main  # the one allowed upward import

    return adapter_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
