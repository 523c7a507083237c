"""The ``nr-reloc`` command line.

Each subcommand lives in its own module ``nr_reloc.cli.<name>`` exposing
``register(subparsers)``, which adds a parser whose ``func`` attribute runs it and returns an
exit code. Modules are discovered, so adding a subcommand never touches this file.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import signal
import sys
import threading

import nr_reloc.bags  # noqa: F401  (registers the bag loader: every command that opens sequences opens bags too)
from nr_reloc.errors import NrRelocError, UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nr-reloc",
        description="Camera relocalization by neural routing through space partitions (Dong et al., CVPR 2021).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--threads", type=int, default=1, metavar="N",
                        help="CPU threads of torch (default 1: the routing networks are small, and one thread per "
                        "process is as fast as two on an idle 2-core machine and much faster on a busy one)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else 2
    import torch

    torch.set_num_threads(args.threads)
    # SIGTERM (a service manager, `timeout`, a container stop) unwinds like an exception, so every
    # command's cleanup runs: partial outputs are removed, existing maps and bags stay as they were.
    # (Only the main thread may set handlers; the previous one comes back afterwards, for callers that
    # run commands in-process.)
    previous = signal.signal(signal.SIGTERM, _terminate) if threading.current_thread() is threading.main_thread() else None
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"nr-reloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except NrRelocError as e:
        print(f"nr-reloc {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Terminated:
        # The command's own cleanup has run while the exception unwound. Leave now: tearing down the
        # interpreter with DDS participants and torch loaded takes over a second, and whoever sent
        # SIGTERM (a service manager, a launch file) expects the process gone at once.
        print("terminated", file=sys.stderr)
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(143)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM (a BaseException, so ``except Exception`` does not swallow it)."""


def _terminate(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise Terminated()


if __name__ == "__main__":
    sys.exit(main())
