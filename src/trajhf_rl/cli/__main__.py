"""``python -m trajhf_rl.cli``: the same as ``trajhf-rl``."""

import sys

from trajhf_rl.cli import main

if __name__ == "__main__":
    sys.exit(main())
