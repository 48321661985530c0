"""Where a result came from: the code version (the last commit that changed src/, recipes/ or envs/,
``+dirty`` with uncommitted changes there), a cache key that changes with any edit of that code, a
hash of the config that measured it, and a fingerprint of a pipeline folder's inputs.

Examples:
    >>> a = config_hash({"rows": ["a"], "out": "x"}, exclude=("out",))
    >>> a == config_hash({"rows": ["a"], "out": "y"}, exclude=("out",))
    True
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
from collections.abc import Iterable
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]  # the checkout (src/trajhf_rl/experiments/ -> the repository)
CODE_PATHS = ("src", "recipes", "envs")


@functools.cache
def code_version() -> str:
    """The last git commit that changed the code (src, recipes, envs), with ``+dirty`` when the working
    tree has uncommitted changes there; commits of docs alone do not change it. Outside a git checkout
    (an installed package): the package version. Read once per process."""
    if not (REPO / ".git").exists():
        from trajhf_rl import __version__

        return f"trajhf-rl {__version__} (installed)"
    try:
        sha = subprocess.run(
            ["git", "log", "-1", "--format=%h", "--", *CODE_PATHS], cwd=REPO, capture_output=True, text=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain", *CODE_PATHS], cwd=REPO, capture_output=True, text=True)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


@functools.cache
def code_key() -> str:
    """What caches are keyed by: :func:`code_version`, and with uncommitted changes to the code a hash
    of them (the diff and the untracked files), so that editing the code reruns every job."""
    v = code_version()
    if not v.endswith("+dirty"):
        return v
    h = hashlib.sha256()
    for cmd in (
        ["git", "diff", "HEAD", "--", *CODE_PATHS],
        ["git", "ls-files", "--others", "--exclude-standard", *CODE_PATHS],
    ):
        h.update(subprocess.run(cmd, cwd=REPO, capture_output=True).stdout)
    return f"{v}:{h.hexdigest()[:12]}"


def config_hash(cfg: dict, exclude: Iterable[str] = ()) -> str:
    """A short hash of a resolved config without the top-level keys ``exclude`` (where things go, not
    how they are measured)."""
    skip = set(exclude)
    c = {k: v for k, v in cfg.items() if k not in skip}
    return hashlib.sha256(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()[:12]


@functools.cache
def inputs_fingerprint(base: str) -> str:
    """A hash of what a pipeline folder gives every job: the pretrained planner, reward model and judge
    weights and the cards of D_p and the data splits (a folder generated again reruns the jobs)."""
    b = Path(base)
    h = hashlib.sha256()
    files = [*sorted(b.glob("pretrain/model/*")), *sorted(b.glob("reward_model/model/*"))]
    files += [*sorted(b.glob("judge_model/model/*")), *sorted(b.glob("dp*/card.json"))]
    files += sorted(b.glob("data/*/card.json"))
    for f in files:
        if f.is_file():
            h.update(str(f.relative_to(b)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]
