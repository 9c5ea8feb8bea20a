"""``python -m model.eval --data DIR --weights FILE ...`` (see :mod:`model.eval.run`)."""

import sys

from model.eval.run import main

if __name__ == "__main__":
    sys.exit(main())
