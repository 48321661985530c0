"""A blind pairwise study: scenes, two models' plans, a target style and the annotators.

On disk (``STUDY/``):

- ``study.json``: style, instruction, the two models (names and checkpoints), scene source.
- ``scenes/``: the study's scenes (a tensordict memmap) and ``plans.pt`` (the two plans per scene).
- ``study.sqlite``: annotators (sha256 of their access token), assignments (per annotator and
  scene: a random public pair id, which model is shown as A, the two colours, the queue
  position) and answers. SQLite in WAL mode; one transaction per answer and a UNIQUE
  assignment per answer, so a crash or concurrent annotators lose nothing and count nothing twice.
- ``tokens.json`` (mode 600): the access tokens, for the study owner to hand out.

Judgements are stored from the annotator's view (A / tie / B) and, resolved server-side, for the
models: +1 when model 1's plan was preferred, -1 for model 2, 0 for a tie.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import secrets
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from trajhf_rl.keys import PREF, SCENE

# colour-blind-safe pairs (Okabe-Ito), drawn at random per assignment
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9")
CHOICES = {"A": 1, "tie": 0, "B": -1}  # from the annotator's view

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS annotators (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    token_sha256 TEXT NOT NULL UNIQUE
);
CREATE TABLE IF NOT EXISTS assignments (
    id INTEGER PRIMARY KEY,
    pair_id TEXT NOT NULL UNIQUE,
    annotator_id INTEGER NOT NULL REFERENCES annotators(id),
    item INTEGER NOT NULL,
    position INTEGER NOT NULL,
    a_is_model_1 INTEGER NOT NULL,
    colour_a TEXT NOT NULL,
    colour_b TEXT NOT NULL,
    UNIQUE (annotator_id, item)
);
CREATE TABLE IF NOT EXISTS answers (
    id INTEGER PRIMARY KEY,
    assignment_id INTEGER NOT NULL UNIQUE REFERENCES assignments(id),
    choice TEXT NOT NULL CHECK (choice IN ('A', 'tie', 'B')),
    judgement INTEGER NOT NULL CHECK (judgement IN (-1, 0, 1)),
    created_at REAL NOT NULL
);
"""


class StudyError(ValueError):
    """A study folder or its inputs are not usable (the message names the file or field)."""


class AnswerError(Exception):
    """An answer that cannot be stored; ``status`` is the HTTP status the server replies with."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass
class Assignment:
    id: int
    pair_id: str
    annotator_id: int
    item: int
    position: int
    a_is_model_1: bool
    colour_a: str
    colour_b: str


def create_study(
    out: str | os.PathLike,
    scenes: TensorDict,
    plans_1: torch.Tensor,
    plans_2: torch.Tensor,
    *,
    models: tuple[dict, dict],
    style: str,
    instruction: str,
    annotators: list[str],
    seed: int = 0,
    meta: dict | None = None,
) -> dict[str, str]:
    """Write a study folder; return ``{annotator: token}`` (also in ``tokens.json``, mode 600).

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> tokens = create_study(d + "/s", empty_scenes(2), torch.zeros(2, 8, 3), torch.ones(2, 8, 3),
        ...     models=({"name": "m1"}, {"name": "m2"}), style="aggressive", instruction="Which is sportier?",
        ...     annotators=["ann1", "ann2"])
        >>> sorted(tokens), Study(d + "/s").progress(tokens["ann1"])
        (['ann1', 'ann2'], (0, 2))
    """
    out = Path(out)
    if (out / "study.json").exists():
        raise StudyError(f"{out}: already holds a study (study.json); choose a new folder")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StudyError(f"{out}: exists and is not an empty folder; choose a new folder for the study")
    n = scenes.batch_size[0]
    if n == 0:
        raise StudyError("a study needs at least one scene")
    for name, p in (("plans_1", plans_1), ("plans_2", plans_2)):
        if p.shape[:1] != (n,) or p.ndim != 3 or p.shape[-1] < 2:
            raise StudyError(f"{name}: expected shape [{n}, L, >=2], got {tuple(p.shape)}")
    names = [a.strip() for a in annotators if a.strip()]
    if not names or len(set(names)) != len(names):
        raise StudyError(f"annotators must be distinct, non-empty names, got {annotators!r}")
    out.mkdir(parents=True, exist_ok=True)
    scenes.clone().memmap_(out / "scenes")
    torch.save({"plans_1": plans_1.float().cpu(), "plans_2": plans_2.float().cpu()}, out / "plans.pt")
    rng = random.Random(seed)
    tokens = {a: secrets.token_urlsafe(16) for a in names}
    # the database (token hashes, answers) and the tokens are the owner's alone: created 0600, never widened
    os.close(os.open(out / "study.sqlite", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    con = sqlite3.connect(out / "study.sqlite")
    con.execute("PRAGMA journal_mode=WAL")
    con.executescript(SCHEMA_SQL)
    with con:
        for a in names:
            cur = con.execute("INSERT INTO annotators (name, token_sha256) VALUES (?, ?)", (a, token_hash(tokens[a])))
            aid = cur.lastrowid
            order = list(range(n))
            rng.shuffle(order)
            for pos, item in enumerate(order):
                ca, cb = rng.sample(PALETTE, 2)
                con.execute(
                    "INSERT INTO assignments (pair_id, annotator_id, item, position, a_is_model_1, colour_a, colour_b) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (secrets.token_hex(12), aid, item, pos, int(rng.random() < 0.5), ca, cb),
                )
    con.close()
    info = {
        "style": style,
        "instruction": instruction,
        "models": list(models),
        "scenes": n,
        "annotators": names,
        "seed": seed,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        **(meta or {}),
    }
    (out / "study.json").write_text(json.dumps(info, indent=2))
    fd = os.open(out / "tokens.json", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(tokens, indent=2))
    return tokens


class Study:
    """An opened study folder. Every method opens its own SQLite connection (thread-safe use)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not (self.path / "study.json").is_file():
            raise StudyError(f"{self.path}: not a study (no study.json); create one with `trajhf-rl label create`")
        self.info = json.loads((self.path / "study.json").read_text())
        self._scenes: TensorDict | None = None
        self._plans: dict | None = None

    # -- storage
    def connect(self) -> sqlite3.Connection:
        db = self.path / "study.sqlite"
        if not db.is_file():  # never create an empty database in place of a lost one
            raise StudyError(f"{self.path}: study.sqlite is missing (the study's answers); nothing was created")
        con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=rw", uri=True, timeout=30.0, isolation_level=None)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=FULL")
        con.execute("PRAGMA busy_timeout=30000")
        return con

    @property
    def scenes(self) -> TensorDict:
        if self._scenes is None:
            self._scenes = TensorDict.load_memmap(self.path / "scenes")
        return self._scenes

    @property
    def plans(self) -> dict:
        if self._plans is None:
            self._plans = torch.load(self.path / "plans.pt", weights_only=True)
        return self._plans

    def tokens(self) -> dict[str, str]:
        f = self.path / "tokens.json"
        return json.loads(f.read_text()) if f.is_file() else {}

    # -- annotators and their queues
    def annotator(self, token: str, con: sqlite3.Connection | None = None) -> tuple[int, str] | None:
        """(id, name) of the annotator with this token, or None."""
        own = con is None
        con = con or self.connect()
        try:
            row = con.execute("SELECT id, name FROM annotators WHERE token_sha256 = ?", (token_hash(token),)).fetchone()
        finally:
            if own:
                con.close()
        return (int(row[0]), str(row[1])) if row else None

    def _assignment(self, row) -> Assignment:
        return Assignment(int(row[0]), row[1], int(row[2]), int(row[3]), int(row[4]), bool(row[5]), row[6], row[7])

    _COLS = "s.id, s.pair_id, s.annotator_id, s.item, s.position, s.a_is_model_1, s.colour_a, s.colour_b"

    def next_assignment(self, annotator_id: int) -> Assignment | None:
        """The annotator's first unanswered assignment in queue order, or None when done."""
        con = self.connect()
        try:
            row = con.execute(
                f"SELECT {self._COLS} FROM assignments s LEFT JOIN answers a ON a.assignment_id = s.id "
                "WHERE s.annotator_id = ? AND a.id IS NULL ORDER BY s.position LIMIT 1",
                (annotator_id,),
            ).fetchone()
        finally:
            con.close()
        return self._assignment(row) if row else None

    def assignment(self, pair_id: str) -> Assignment | None:
        con = self.connect()
        try:
            row = con.execute(f"SELECT {self._COLS} FROM assignments s WHERE s.pair_id = ?", (pair_id,)).fetchone()
        finally:
            con.close()
        return self._assignment(row) if row else None

    def progress(self, token: str) -> tuple[int, int]:
        """(answered, total) for the annotator with ``token``."""
        con = self.connect()
        try:
            who = self.annotator(token, con)
            if who is None:
                raise AnswerError(401, "unknown access token")
            total, done = con.execute(
                "SELECT COUNT(s.id), COUNT(a.id) FROM assignments s LEFT JOIN answers a ON a.assignment_id = s.id "
                "WHERE s.annotator_id = ?",
                (who[0],),
            ).fetchone()
        finally:
            con.close()
        return int(done), int(total)

    def record_answer(self, token: str, pair_id: str, choice: str) -> int:
        """Store one answer in its own transaction; return the judgement for model 1 (+1/0/-1).

        Raises :class:`AnswerError` with the HTTP status: 400 bad choice, 401 unknown token,
        403 another annotator's pair, 404 unknown pair id, 409 already answered.
        """
        if choice not in CHOICES:
            raise AnswerError(400, f"field 'choice' must be one of {sorted(CHOICES)}, got {choice!r}")
        con = self.connect()
        try:
            con.execute("BEGIN IMMEDIATE")
            try:
                who = self.annotator(token, con)
                if who is None:
                    raise AnswerError(401, "unknown access token")
                row = con.execute(
                    "SELECT id, annotator_id, a_is_model_1 FROM assignments WHERE pair_id = ?", (pair_id,)
                ).fetchone()
                if row is None:
                    raise AnswerError(404, f"unknown pair id {pair_id!r}")
                if int(row[1]) != who[0]:
                    raise AnswerError(403, "this pair belongs to another annotator")
                shown = CHOICES[choice]
                judgement = shown if row[2] else -shown
                try:
                    con.execute(
                        "INSERT INTO answers (assignment_id, choice, judgement, created_at) VALUES (?, ?, ?, ?)",
                        (int(row[0]), choice, judgement, time.time()),
                    )
                except sqlite3.IntegrityError:
                    raise AnswerError(409, "this pair was already answered") from None
                con.execute("COMMIT")
                return judgement
            except BaseException:
                con.execute("ROLLBACK")
                raise
        finally:
            con.close()

    # -- results
    def judgements(self) -> dict[str, dict[int, int]]:
        """``{annotator: {item: judgement for model 1}}`` over the stored answers."""
        con = self.connect()
        try:
            rows = con.execute(
                "SELECT n.name, s.item, a.judgement FROM answers a JOIN assignments s ON s.id = a.assignment_id "
                "JOIN annotators n ON n.id = s.annotator_id ORDER BY n.name, s.item"
            ).fetchall()
            names = [r[0] for r in con.execute("SELECT name FROM annotators ORDER BY id")]
        finally:
            con.close()
        out: dict[str, dict[int, int]] = {n: {} for n in names}
        for name, item, j in rows:
            out[name][int(item)] = int(j)
        return out

    def answer_count(self) -> int:
        con = self.connect()
        try:
            return int(con.execute("SELECT COUNT(*) FROM answers").fetchone()[0])
        finally:
            con.close()

    def boe(self) -> dict:
        """BOE of model 1 against model 2 per annotator (over the scenes they answered) and averaged,
        with :func:`trajhf_rl.evaluation.boe.boe`, the code of the automatic judges."""
        from trajhf_rl.evaluation.boe import boe

        per, counts = {}, {}
        for name, items in self.judgements().items():
            counts[name] = len(items)
            if items:
                per[name] = boe(torch.tensor(list(items.values())))["boe"]
        m1, m2 = (m.get("name", f"model {i + 1}") for i, m in enumerate(self.info["models"]))
        return {
            "model_1": m1,
            "model_2": m2,
            "style": self.info["style"],
            "per_annotator": per,
            "answers": counts,
            "boe": float(sum(per.values()) / len(per)) if per else float("nan"),
            "annotators_with_answers": len(per),
        }

    def export_pairs(self, out: str | os.PathLike) -> int:
        """Non-tie answers as preference pairs (scene keys + ``pref.chosen`` / ``pref.rejected``),
        one row per answer, written as a tensordict memmap; returns the number of pairs."""
        out = Path(out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise StudyError(f"{out}: exists and is not an empty folder; export into a new folder")
        rows, chosen, rejected = [], [], []
        p1, p2 = self.plans["plans_1"], self.plans["plans_2"]
        for items in self.judgements().values():
            for item, j in items.items():
                if j == 0:
                    continue
                rows.append(item)
                chosen.append(p1[item] if j > 0 else p2[item])
                rejected.append(p2[item] if j > 0 else p1[item])
        if not rows:
            raise StudyError(f"{self.path}: no non-tie answers to export")
        td = self.scenes[torch.tensor(rows)].clone()
        td.set(PREF.chosen, _with_heading(torch.stack(chosen)))
        td.set(PREF.rejected, _with_heading(torch.stack(rejected)))
        td.set(PREF.raw, td.get(PREF.rejected).clone())
        td.set(SCENE.scene_id, torch.arange(len(rows)))
        # written whole into a hidden sibling, then renamed: a killed export leaves no partial folder
        tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            td.memmap_(tmp)
            if out.is_dir():  # the empty folder the caller made
                out.rmdir()
            tmp.rename(out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return len(rows)


def _with_heading(p: torch.Tensor) -> torch.Tensor:
    if p.shape[-1] >= 3:
        return p[..., :3]
    from trajhf_rl.diffusion.actions import with_heading

    return with_heading(p)
