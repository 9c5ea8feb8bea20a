"""python -m model.synth {generate,domes,check,bench} ..."""

import sys

from model.synth.cli import main

if __name__ == "__main__":
    sys.exit(main())
