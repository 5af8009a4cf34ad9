"""The ``bop-oneviewall`` command. Thin: each sub-command lives in the module that owns it and
registers itself through ``add_parser(subparsers)`` and a ``main(args)`` function."""

from __future__ import annotations

import argparse
import importlib
import sys

from bop_oneviewall.runtime import tune_malloc

from .errors import BopInputError

# sub-command name -> module implementing add_parser(subparsers) and main(args) -> int
SUBCOMMANDS = {
    "check": "bop_toolkit_adapter.formats.submission",
    "eval": "bop_toolkit_adapter.eval.api",
    "eval-all": "bop_toolkit_adapter.eval.all_datasets",
    "make-mini": "bop_toolkit_adapter.sim.mini",
    "run": "bop_toolkit_adapter.run",
    "train": "bop_oneviewall.train.cli",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command's parser with every sub-command (``only``: just that one, so that ``run`` does
    not import the evaluation, mini-split and training modules: about a second per call)."""
    parser = argparse.ArgumentParser(
        prog="bop-oneviewall",
        description="OneViewAll (model-free 6D pose from one RGB-D reference view) on the BOP benchmark.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module_name in SUBCOMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)  # a broken sub-command fails loudly, never vanishes
        p = module.add_parser(sub)
        p.set_defaults(_handler=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # a known sub-command first: only its module is imported; anything else (--help, a typo) gets
    # the full parser, which lists (and imports) every sub-command
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    args._argv = argv  # the command line, for the records a sub-command writes
    tune_malloc()  # freed memory kept for reuse: the same results, less time in the kernel (runtime.py)
    try:
        return int(args._handler(args) or 0)
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished work is kept; run the same command again to resume", file=sys.stderr)
        return 130


def console_main() -> None:
    """The ``bop-oneviewall`` console script: :func:`main`, then the process ends at once
    (integrity/fast_exit.py: the atexit handlers run and the streams are flushed, but the
    interpreter's teardown of its modules, about half a second with torch loaded, is skipped)."""
    from .integrity.fast_exit import exit_now

    exit_now(main())


if __name__ == "__main__":
    console_main()
