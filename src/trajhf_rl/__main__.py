"""``python -m trajhf_rl``: the ``trajhf-rl`` command line."""

import sys

from trajhf_rl.cli import main

if __name__ == "__main__":
    sys.exit(main())
