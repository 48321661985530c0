"""Records of a comparison experiment: one style's raw results with the code and config they come
from, so a report can merge styles run apart (a style per session or per machine), and never styles
of another code version or config.

Examples:
    >>> len(config_hash({"rows": {}, "out": "a"})) == len(config_hash({"rows": {}, "out": "b"}))
    True
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

from trajhf_rl import jsonio
from trajhf_rl.experiments import provenance
from trajhf_rl.experiments.jobs import style_entry
from trajhf_rl.experiments.provenance import config_hash as _config_hash

# the keys that say where things go, which styles and how many processes run them, not how each style is
# measured (a style's jobs do not depend on the other styles; its folder's contents: inputs_fingerprint)
PLACEMENT_KEYS = ("styles", "out", "docs", "figures", "records", "run_styles", "workers")


def config_hash(cfg: dict) -> str:
    """A short hash of how the experiment measures a style: its resolved config without the placement
    keys (``PLACEMENT_KEYS``); the report's header names it, and records of styles run apart must share
    it."""
    return _config_hash(cfg, exclude=PLACEMENT_KEYS)


def record_path(cfg: dict, style: str) -> Path:
    return Path(cfg["records"]) / f"{style.replace('@', '_')}.json"


def write_record(cfg: dict, style: str, st: dict, evals: list[dict], timings: list[dict]) -> Path:
    """One style's raw results (its evaluations, closed-loop results, reward-model lines and run
    times) in ``records/STYLE.json``, with the code and config they come from: a later run of the same
    code and config with ``run_styles`` leaving this style out reports it from here (a style per
    session on a small machine, or per machine)."""
    folder = style_entry(cfg, style)[0]
    rec = {
        "style": style,
        "code_version": provenance.code_version(),
        "code_key": provenance.code_key(),
        "config_hash": config_hash(cfg),
        "inputs": provenance.inputs_fingerprint(str(folder)),
        "written": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "evals": evals,
        "timings": timings,
        **st,
    }
    f = record_path(cfg, style)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(jsonio.dumps(rec, indent=1))
    tmp.replace(f)
    return f


def load_record(cfg: dict, style: str) -> dict | None:
    """A style's record (:func:`write_record`), refused unless it comes from this code and config;
    None when there is none yet (the report leaves the style out and says so)."""
    if not cfg.get("records"):
        raise ValueError(
            f"run_styles leaves out {style!r} but records is not set: give records=DIR, the folder holding "
            f"{style}.json from a run with run_styles=[{style}]"
        )
    f = record_path(cfg, style)
    if not f.is_file():
        logging.getLogger("trajhf_rl.experiments").info(
            "[experiment] %s: no record of style %r yet, left out of the report", f, style
        )
        return None
    rec = json.loads(f.read_text())
    for key, now in (("code_key", provenance.code_key()), ("config_hash", config_hash(cfg))):
        if rec.get(key) != now:
            raise ValueError(
                f"{f}: {key} is {rec.get(key)!r}, this run's is {now!r}: a report mixes no code versions or "
                f"configs; run {style!r} again with run_styles=[{style}]"
            )
    return rec


def _rel(path: Path, cfg: dict) -> str:
    """Figure links relative to where the Markdown is copied (docs) or to OUT (``..`` where needed).

    Examples:
        >>> _rel(Path("docs/figures/a/x.png"), {"docs": "docs/results/a.md", "out": "runs/x"})
        '../figures/a/x.png'
    """
    where = Path(cfg["docs"]).parent if cfg.get("docs") else Path(cfg["out"])
    return os.path.relpath(Path(path).resolve(), where.resolve())


def log_page(title: str, body: list[str] | str, *, driver: str, config: dict | None, code: str | None = None) -> str:
    """A results-log page (``docs/results/``): its title, then the stamp every page carries (the driver
    that wrote it, the date, the code version and the config hash), then ``body``.

    Examples:
        >>> page = log_page("T", ["a figure"], driver="recipes/x.py", config={"k": 1}, code="abc1234")
        >>> page.splitlines()[2].startswith("Written by `recipes/x.py` on ")
        True
    """
    stamp = (
        f"Written by `{driver}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; code version "
        f"`{code or provenance.code_version()}`"
        + ("" if config is None else f"; config hash `{_config_hash(config)}`")
        + "."
    )
    lines = body.splitlines() if isinstance(body, str) else list(body)
    return "\n".join([f"# {title}", "", stamp, "", *lines]).rstrip("\n") + "\n"
