"""``regolab``, the command (the script of pyproject.toml): the runtime's subcommands
(``nodes.runtime.cli``: launch, nodes, topics, echo, hz, call, record, play, keys) with the
application's: ``regolab match`` (the stereo matcher on files, ``nodes.stereo.cli``),
``regolab campaign`` (several terrain models one after another, ``nodes.campaign``), and the
view channels of ``nodes.viewer.views`` in every ``regolab record``."""

from __future__ import annotations

import sys


def _match(argv: list[str]) -> int:
    from nodes.stereo.cli import main as match_main

    return match_main(argv)


def _campaign(argv: list[str]) -> int:
    from nodes.campaign import main as campaign_main

    return campaign_main(argv)


COMMANDS = {
    "match": ("stereo matching on files (nodes.stereo.cli)", _match),
    "campaign": ("a launch file over several terrain models (nodes.campaign)", _campaign),
}


def main(argv: list[str] | None = None) -> int:
    from nodes.runtime.cli import main as runtime_main

    return runtime_main(argv, COMMANDS, views="nodes.viewer.views")


if __name__ == "__main__":
    sys.exit(main())
