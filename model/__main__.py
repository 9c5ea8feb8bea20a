"""``python -m model``: command-line tools on the model package.

Subcommands:
    info --preset NAME    JSON with the parameter count of every network and the forward GFLOPs
"""

from __future__ import annotations

import argparse
import json
import sys

from model.config import PRESETS

__all__ = ["build_parser", "main"]


def _cmd_info(args: argparse.Namespace) -> int:
    from model.info import model_info

    print(json.dumps(model_info(args.preset), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser; add a subcommand with ``sub.add_parser(...)`` and ``set_defaults(func=...)``."""
    parser = argparse.ArgumentParser(prog="python -m model", description="urbanlight model tools")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    info = sub.add_parser(
        "info",
        help="parameter counts and GFLOPs of a preset (JSON)",
        description="Print {preset, params, total, total_inference, gflops: {global, per_pixel}} as JSON. "
        "Networks are built on the meta device (no weights). GFLOPs: 1 MAC = 2 FLOPs, convolutions and "
        "linear layers only, batch 1; 'global' = backbone + M_vis + global heads + hourglass per image, "
        "'per_pixel' = local MLP + R_app + D_sil for one pixel.",
    )
    info.add_argument("--preset", required=True, choices=list(PRESETS), help="width preset")
    info.set_defaults(func=_cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
