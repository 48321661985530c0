"""The local web server of a study: one page per pair, answers stored in SQLite as they come.

Routes (``TOKEN`` is the annotator's access token; every route under it sees only that
annotator's queue and answers):

- ``GET /``: enter a token. ``GET /enter?token=TOKEN`` redirects to the queue.
- ``GET /a/TOKEN``: the next unanswered pair (BEV scene, plans A and B in random order and
  colours, the style instruction, buttons and keys A / T / B, progress), or a done page.
- ``POST /a/TOKEN/answer`` (form: ``pair_id``, ``choice`` = A | tie | B): store the answer in
  one transaction, then 303 back to the queue. JSON clients (``Accept: application/json``) get
  ``{"ok": true, "answered": k, "total": n}``. Errors: 400 malformed form, 401 unknown token,
  403 another annotator's pair, 404 unknown pair id, 409 already answered, 413 body too large.
- ``GET /a/TOKEN/progress``: ``{"answered": k, "total": n}``. ``GET /healthz``: ``ok``.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import threading
from collections.abc import Callable
from html import escape
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

from trajhf_rl.labeling.render import plan_speed, scene_svg
from trajhf_rl.labeling.study import AnswerError, Study

log = logging.getLogger(__name__)
TOKEN_RE = re.compile(r"^[A-Za-z0-9_-]{8,64}$")
PAIR_RE = re.compile(r"^[0-9a-f]{24}$")
MAX_BODY = 2048

STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5rem auto;max-width:1000px;color:#222}
.scene svg{width:100%;height:auto;border-radius:6px}
.legend span{margin-right:1.5rem;font-weight:600}
button{font-size:1.1rem;padding:.6rem 1.2rem;margin-right:.8rem;cursor:pointer}
#progress{color:#555}
.error{color:#a00}
"""

KEYS_JS = """
<script>
(function(){
  var sent=false, f=document.getElementById('answer');
  f.addEventListener('submit', function(e){ if(sent){ e.preventDefault(); } sent=true; });
  document.addEventListener('keydown', function(e){
    var m={a:'A',t:'tie',b:'B'}[e.key.toLowerCase()];
    if(m && !sent){ document.querySelector('button[value="'+m+'"]').click(); }
  });
})();
</script>
"""


def _page(title: str, body: str) -> bytes:
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{escape(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{STYLE}</style></head>'
        f"<body>{body}</body></html>"
    ).encode()


class StudyServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, addr, study: Study, quiet: bool = True):
        super().__init__(addr, StudyHandler)
        self.study, self.quiet = study, quiet
        _ = study.scenes, study.plans  # load once, before any request thread reads them
        self.render_lock = threading.Lock()


class StudyHandler(BaseHTTPRequestHandler):
    server: StudyServer
    server_version = "trajhf-label/1"
    protocol_version = "HTTP/1.1"  # keep-alive; every response carries a Content-Length

    def log_message(self, fmt: str, *args) -> None:
        if not self.server.quiet:
            sys.stderr.write(f"{self.address_string()} - {fmt % args}\n")

    # -- responses
    def _wants_json(self) -> bool:
        return "application/json" in (self.headers.get("Accept") or "")

    def _send(self, status: int, body: bytes, ctype: str = "text/html; charset=utf-8", headers: dict | None = None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: dict) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        if self._wants_json():
            self._json(status, {"error": message, "status": status})
        else:
            phrase = HTTPStatus(status).phrase
            self._send(
                status, _page(phrase, f'<h1>{status} {escape(phrase)}</h1><p class="error">{escape(message)}</p>')
            )

    def _redirect(self, location: str) -> None:
        self._send(303, b"", headers={"Location": location})

    # -- routing
    def _route(self) -> tuple[str, str | None, str]:
        parts = urlsplit(self.path)
        segs = [s for s in parts.path.split("/") if s]
        if len(segs) >= 2 and segs[0] == "a":
            if not TOKEN_RE.match(segs[1]):
                raise AnswerError(401, "unknown access token")
            return "/".join(["a", *segs[2:]]), segs[1], parts.query
        return "/".join(segs), None, parts.query

    def do_GET(self) -> None:  # noqa: N802
        try:
            route, token, query = self._route()
            if route == "":
                body = (
                    "<h1>TrajHF preference study</h1><form action='/enter' method='get'>"
                    "<label>Access token <input name='token' autofocus></label> <button>Start</button></form>"
                )
                return self._send(200, _page("TrajHF study", body))
            if route == "healthz":
                return self._send(200, b"ok", "text/plain")
            if route == "enter":
                tok = (parse_qs(query).get("token") or [""])[0].strip()
                if not TOKEN_RE.match(tok) or self.server.study.annotator(tok) is None:
                    raise AnswerError(401, "unknown access token")
                return self._redirect(f"/a/{tok}")
            if route == "a":
                return self._queue(token)
            if route == "a/progress":
                done, total = self.server.study.progress(token)
                return self._json(200, {"answered": done, "total": total})
            raise AnswerError(404, f"no page at {urlsplit(self.path).path}")
        except AnswerError as e:
            self._error(e.status, str(e))

    def _queue(self, token: str) -> None:
        study = self.server.study
        who = study.annotator(token)
        if who is None:
            raise AnswerError(401, "unknown access token")
        done, total = study.progress(token)
        a = study.next_assignment(who[0])
        style = escape(study.info["style"])
        if a is None:
            body = f"<h1>All done, thank you</h1><p id='progress'>{done} of {total} pairs answered.</p>"
            return self._send(200, _page("Study complete", body))
        p1, p2 = study.plans["plans_1"][a.item].numpy(), study.plans["plans_2"][a.item].numpy()
        plan_a, plan_b = (p1, p2) if a.a_is_model_1 else (p2, p1)
        svg = scene_svg(study.scenes[a.item], plan_a, plan_b, a.colour_a, a.colour_b)
        body = (
            f"<h1>Which plan drives more like the <em>{style}</em> style?</h1>"
            f"<p class='instruction'>{escape(study.info['instruction'])}</p>"
            f"<p id='progress'>Pair {done + 1} of {total} ({done} answered)</p>"
            f"<div class='scene'>{svg}</div>"
            f"<p class='legend'><span id='legend-a' style='color:{escape(a.colour_a)}'>&#9679; Plan A (solid), "
            f"{plan_speed(plan_a):.1f} m/s</span>"
            f"<span id='legend-b' style='color:{escape(a.colour_b)}'>&#9632; Plan B (dashed), "
            f"{plan_speed(plan_b):.1f} m/s</span>"
            "<span style='color:#777;font-weight:400'>white box: the ego car; dots: where it was</span></p>"
            f"<form id='answer' method='post' action='/a/{token}/answer'>"
            f"<input type='hidden' name='pair_id' value='{a.pair_id}'>"
            "<button type='submit' name='choice' value='A' id='btn-a'>A is better <kbd>A</kbd></button>"
            "<button type='submit' name='choice' value='tie' id='btn-tie'>Tie <kbd>T</kbd></button>"
            "<button type='submit' name='choice' value='B' id='btn-b'>B is better <kbd>B</kbd></button>"
            f"</form>{KEYS_JS}"
        )
        self._send(200, _page(f"Pair {done + 1} of {total}", body))

    def do_POST(self) -> None:  # noqa: N802
        try:
            route, token, _ = self._route()
            if route != "a/answer":
                raise AnswerError(404, f"no form at {urlsplit(self.path).path}")
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/x-www-form-urlencoded":
                raise AnswerError(400, f"expected a form (application/x-www-form-urlencoded), got {ctype or 'none'!r}")
            try:
                length = int(self.headers.get("Content-Length") or "")
            except ValueError:
                raise AnswerError(400, "missing or invalid Content-Length") from None
            if length > MAX_BODY:
                raise AnswerError(413, f"form body of {length} bytes exceeds {MAX_BODY}")
            raw = self.rfile.read(length)
            try:
                form = parse_qs(raw.decode("utf-8"), strict_parsing=True, max_num_fields=8, errors="strict")
            except (UnicodeDecodeError, ValueError) as e:
                raise AnswerError(400, f"malformed form data: {e}") from None
            unknown = set(form) - {"pair_id", "choice"}
            if unknown:
                raise AnswerError(400, f"unknown form fields {sorted(unknown)}; expected pair_id and choice")
            for key in ("pair_id", "choice"):
                if len(form.get(key, [])) != 1:
                    raise AnswerError(400, f"form field {key!r} must be given exactly once")
            pair_id, choice = form["pair_id"][0], form["choice"][0]
            if not PAIR_RE.match(pair_id):
                raise AnswerError(404, f"unknown pair id {pair_id[:40]!r}")
            self.server.study.record_answer(token, pair_id, choice)
            if self._wants_json():
                done, total = self.server.study.progress(token)
                return self._json(200, {"ok": True, "answered": done, "total": total})
            self._redirect(f"/a/{token}")
        except AnswerError as e:
            self._error(e.status, str(e))


def serve(
    study_dir: str,
    host: str = "127.0.0.1",
    port: int = 8765,
    quiet: bool = True,
    announce: Callable[[str], None] | None = None,
) -> None:
    """Serve a study until interrupted; ``announce`` (default: the logger) gets the address and
    each annotator's URL, one line each (the CLI prints them)."""
    say = announce or log.info
    study = Study(study_dir)
    httpd = StudyServer((host, port), study, quiet=quiet)
    h, p = httpd.server_address[:2]
    say(f"serving study {study.path} on http://{h}:{p}")
    for name, tok in study.tokens().items():
        say(f"  {name}: http://{h}:{p}/a/{tok}")
    try:
        httpd.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        httpd.server_close()
