"""The `anymole` command: the core's command line with this pack's nodes for `anymole run`."""

from __future__ import annotations

from typing import Optional, Sequence


def main(argv: Optional[Sequence[str]] = None) -> int:
    from anymole_core.cli import main as core_main

    from . import headless

    return core_main(argv, pack=headless)


if __name__ == "__main__":  # python -m anymole_nodes.cli (or nodes.cli in a checkout)
    raise SystemExit(main())
