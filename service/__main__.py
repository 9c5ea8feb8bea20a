"""``python -m service [--host H] [--port P] [--weights FILE | --random-weights [--preset tiny]]``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from service.server import serve
from service.settings import Settings


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m service", description="Serve the urbanlight HTTP API.")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--weights", type=Path, default=None,
                   help="checkpoint (.pt); default: URBANLIGHT_WEIGHTS, else the shipped weights")
    p.add_argument("--random-weights", action="store_true", help="serve random weights of --preset (testing)")
    p.add_argument("--preset", default=None, help="preset of --random-weights (default tiny)")
    p.add_argument("--log-level", default="info")
    a = p.parse_args(argv)
    overrides = {}
    if a.weights is not None:
        overrides["weights"] = a.weights
    if a.random_weights:
        overrides["random_weights"] = True
    if a.preset is not None:
        overrides["preset"] = a.preset
    settings = Settings(**overrides)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # One worker per process (one model copy); scale by replicas.
    serve(settings, host=a.host, port=a.port, log_level=a.log_level)


if __name__ == "__main__":
    main()
