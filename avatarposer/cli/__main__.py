"""``python -m avatarposer.cli COMMAND ...``: the same as ``python -m avatarposer COMMAND ...``."""
import sys

from . import main

if __name__ == "__main__":
    sys.exit(main())
