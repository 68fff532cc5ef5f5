"""``regolab``, the command (the script of pyproject.toml): the runtime's subcommands
(``nodes.runtime.cli``: launch, nodes, topics, echo, hz, call, record, play, keys) with the
application's: ``regolab match`` (the stereo matcher on files, ``nodes.stereo.cli``), and the
view channels of ``nodes.viewer.views`` in every ``regolab record``."""

from __future__ import annotations

import sys


def _match(argv: list[str]) -> int:
    from nodes.stereo.cli import main as match_main

    return match_main(argv)


COMMANDS = {"match": ("stereo matching on files (nodes.stereo.cli)", _match)}


def main(argv: list[str] | None = None) -> int:
    from nodes.runtime.cli import main as runtime_main

    return runtime_main(argv, COMMANDS, views="nodes.viewer.views")


if __name__ == "__main__":
    sys.exit(main())
