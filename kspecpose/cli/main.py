"""The ``kspecpose`` command: ``kspecpose <generate|evaluate|predict|board|label|demo> [args or Hydra overrides]``."""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS = {
    "generate": ("kspecpose.cli.generate", "write a synthetic specular dataset in BOP format"),
    "evaluate": ("kspecpose.cli.evaluate", "evaluate the cascade or one stage on a BOP split"),
    "predict": ("kspecpose.cli.predict", "estimate poses in one image and draw an overlay"),
    "board": ("kspecpose.cli.board", "write a printable ChArUco board and its board.yaml"),
    "label": ("kspecpose.cli.label", "label photos of parts on a ChArUco board as a BOP dataset"),
    "demo": ("kspecpose.cli.demo", "the main job: generate built-in data, train cpu_quick, evaluate, draw"),
}


# Commands whose work is journalled: a stopped run picks up where it stopped.
RESUMABLE = ("generate", "evaluate", "demo")


def _usage() -> str:
    lines = ["usage: kspecpose <command> [args]", "", "commands:"]
    lines += [f"  {name:<10} {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"kspecpose: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    from hydra.errors import HydraException
    from kornia.core.exceptions import BaseError as KorniaCheckError

    try:
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        if os.environ.get("KSPECPOSE_DEBUG"):
            raise
        again = " (the same command again resumes where it stopped)" if name in RESUMABLE else ""
        print(f"kspecpose {name}: stopped{again}", file=sys.stderr)
        return 130
    except (HydraException, KorniaCheckError) as exc:
        # A mistyped override (or a config Hydra cannot build), or an input a public boundary refused
        # (KORNIA_CHECK's message names the field): the user's to fix, so the message and not a traceback.
        # KSPECPOSE_DEBUG=1 shows the traceback (a check that fails inside the library is a bug to report).
        if os.environ.get("KSPECPOSE_DEBUG"):
            raise
        print(f"kspecpose {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
