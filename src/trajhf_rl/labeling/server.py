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

import io
import json
import logging
import re
import selectors
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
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
SOCKET_TIMEOUT_S = 10.0  # a request must arrive whole within this long, or its connection is dropped
MAX_CONNECTIONS = 16  # handler threads: requests answered at once (idle connections take none)
MAX_OPEN = 512  # open connections; further ones (or more than half of them from one address) get 503
MAX_HEADER = 16384  # bytes of request line and headers
REQUEST_TOO_LARGE = b"HTTP/1.1 431 Request Header Fields Too Large\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
    "img-src 'self' data:; form-action 'self'; frame-ancestors 'none'; base-uri 'none'",
}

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
  // one answer per page; a held key (repeat) or a press within 300 ms of the page loading is the
  // previous pair's double press, not an answer to this pair
  // (body[data-keys="ready"] marks when the keys answer)
  var sent=false, ready=false, f=document.getElementById('answer');
  setTimeout(function(){ ready=true; document.body.setAttribute('data-keys', 'ready'); }, 300);
  f.addEventListener('submit', function(e){ if(sent){ e.preventDefault(); } sent=true; });
  document.addEventListener('keydown', function(e){
    var m={a:'A',t:'tie',b:'B'}[e.key.toLowerCase()];
    if(m && !sent && !e.repeat && ready){ document.querySelector('button[value="'+m+'"]').click(); }
  });
})();
</script>
"""


class _SocketWriter(io.BufferedIOBase):
    """The handler's ``wfile``: every write goes to the socket at once."""

    def __init__(self, sock: socket.socket):
        self._sock = sock

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        self._sock.sendall(b)
        return len(b)


def _page(title: str, body: str) -> bytes:
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{escape(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{STYLE}</style></head>'
        f"<body>{body}</body></html>"
    ).encode()


class _Conn:
    """An open connection: its socket, peer, the bytes read of its next request and the deadline by
    which that request must be complete."""

    __slots__ = ("sock", "addr", "buf", "deadline")

    def __init__(self, sock: socket.socket, addr, buf: bytes, deadline: float):
        self.sock, self.addr, self.buf, self.deadline = sock, addr, bytearray(buf), deadline


def _request_complete(buf: bytearray) -> bool:
    """Whether ``buf`` holds a whole request: its headers and, with a valid Content-Length of at most
    ``MAX_BODY``, its body (an invalid or oversized length is the handler's to refuse, at once)."""
    end = buf.find(b"\r\n\r\n")
    if end < 0:
        return False
    for line in bytes(buf[:end]).split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            value = value.strip()
            if value.isdigit() and len(value) <= 9 and int(value) <= MAX_BODY:
                return len(buf) >= end + 4 + int(value)
            return True
    return True


class StudyServer(ThreadingHTTPServer):
    """The study's HTTP server.

    One reader thread holds every open connection in a selector and reads each request (its headers,
    then a body of at most ``MAX_BODY`` bytes) without a thread of its own; only a complete request
    goes to one of ``max_connections`` handler threads. A request must arrive whole within
    ``timeout_s`` of the connection starting to wait for it: a total deadline, so a client that sends
    one byte a second is dropped as a silent one is, and neither can hold a handler. At most
    ``max_open`` connections are open at once and ``max_per_peer`` (default half of them) from one
    address; further ones get 503. ``allowed_hosts`` (default: the bound address, ``localhost`` and
    ``127.0.0.1``, with the port) are the ``Host`` headers it answers.
    """

    daemon_threads = True

    def __init__(
        self,
        addr,
        study: Study,
        quiet: bool = True,
        *,
        timeout_s: float = SOCKET_TIMEOUT_S,
        max_connections: int = MAX_CONNECTIONS,
        max_open: int = MAX_OPEN,
        max_per_peer: int | None = None,
        allowed_hosts: list[str] | None = None,
    ):
        study.connect().close()  # the answers' database must be there before anyone is served
        super().__init__(addr, StudyHandler)
        self.study, self.quiet, self.timeout_s = study, quiet, float(timeout_s)
        _ = study.scenes, study.plans  # load once, before any request thread reads them
        self.render_lock = threading.Lock()
        self.max_open = int(max_open)
        self.max_per_peer = int(max_per_peer) if max_per_peer is not None else max(1, self.max_open // 2)
        self.handlers = ThreadPoolExecutor(max_workers=int(max_connections), thread_name_prefix="study-handler")
        self._lock = threading.Lock()
        self._open = 0
        self._peers: dict[str, int] = {}
        self._inbox: list[_Conn] = []
        self._stop = threading.Event()
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._reader = threading.Thread(target=self._read_loop, name="study-reader", daemon=True)
        self._reader.start()
        h, p = self.server_address[:2]
        names = {str(h), "localhost", "127.0.0.1", "[::1]"} if allowed_hosts is None else set(allowed_hosts)
        self.allowed_hosts = {n.lower() for n in names} | {f"{n}:{p}".lower() for n in names}

    # a connection: accepted -> read in the selector -> handled on a handler thread -> back to the selector
    def process_request(self, request, client_address):
        peer = str(client_address[0])
        with self._lock:
            full = self._open >= self.max_open or self._peers.get(peer, 0) >= self.max_per_peer
            if not full:
                self._open += 1
                self._peers[peer] = self._peers.get(peer, 0) + 1
        if full:  # too many open connections, or from this peer: refuse this one at once
            try:
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        self._wait_for_request(_Conn(request, client_address, b"", time.monotonic() + self.timeout_s))

    def _wait_for_request(self, conn: _Conn) -> None:
        with self._lock:
            self._inbox.append(conn)
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def _close(self, conn: _Conn) -> None:
        peer = str(conn.addr[0])
        with self._lock:
            self._open -= 1
            self._peers[peer] = self._peers.get(peer, 1) - 1
            if self._peers[peer] <= 0:
                del self._peers[peer]
        try:
            conn.sock.close()
        except OSError:
            pass

    def _dispatch(self, conn: _Conn) -> None:
        """A complete request: to a handler thread (out of the selector, if it was in it)."""
        try:
            self._selector.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.setblocking(True)
        conn.sock.settimeout(self.timeout_s)  # writing the response to a client that does not read
        self.handlers.submit(self._handle, conn)

    def _handle(self, conn: _Conn) -> None:
        try:
            handler = StudyHandler(conn, conn.addr, self)
        except Exception:  # a broken connection (reset mid-response, ...): drop it
            self._close(conn)
            return
        if handler.close_connection or self._stop.is_set():
            self._close(conn)
            return
        conn.buf = bytearray(handler.rfile.read())  # a pipelined next request, if any
        conn.deadline = time.monotonic() + self.timeout_s
        conn.sock.setblocking(False)
        self._wait_for_request(conn)

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._selector.select(timeout=0.1):
                if key.data is None:  # woken: connections to take in
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                    continue
                conn = key.data
                try:
                    chunk = conn.sock.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    chunk = b""
                if not chunk:  # the client closed
                    self._selector.unregister(conn.sock)
                    self._close(conn)
                    continue
                conn.buf += chunk
                if _request_complete(conn.buf):
                    self._dispatch(conn)
                elif len(conn.buf) > MAX_HEADER:  # headers this long are no request of ours
                    self._selector.unregister(conn.sock)
                    try:
                        conn.sock.sendall(REQUEST_TOO_LARGE)
                    except OSError:
                        pass
                    self._close(conn)
            with self._lock:
                new, self._inbox = self._inbox, []
            for conn in new:
                if _request_complete(conn.buf):  # a pipelined request, already read whole
                    self._dispatch(conn)
                else:
                    conn.sock.setblocking(False)
                    self._selector.register(conn.sock, selectors.EVENT_READ, conn)
            now = time.monotonic()
            for key in list(self._selector.get_map().values()):
                if key.data is not None and now >= key.data.deadline:  # silent or dripping: dropped
                    self._selector.unregister(key.fileobj)
                    self._close(key.data)

    def server_close(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        self._reader.join(timeout=2.0)
        for key in list(self._selector.get_map().values()):
            if key.data is not None:
                self._close(key.data)
        self._selector.close()
        self._wake_r.close()
        self._wake_w.close()
        self.handlers.shutdown(wait=False, cancel_futures=True)
        super().server_close()


class StudyHandler(BaseHTTPRequestHandler):
    """One request of a connection, read whole by :class:`StudyServer`'s reader thread."""

    server: StudyServer
    server_version = "trajhf-label/1"
    protocol_version = "HTTP/1.1"  # keep-alive; every response carries a Content-Length

    def setup(self) -> None:
        conn: _Conn = self.request
        self.connection = conn.sock
        self.rfile = io.BytesIO(bytes(conn.buf))
        self.wfile = _SocketWriter(conn.sock)

    def handle(self) -> None:
        self.close_connection = True
        self.handle_one_request()

    def finish(self) -> None:
        pass  # the server keeps the connection for its next request, or closes it

    def handle_one_request(self) -> None:
        try:
            super().handle_one_request()
        except TimeoutError:  # a silent or slow client: drop the connection
            self.close_connection = True

    def send_error(self, code, message=None, explain=None) -> None:
        """The base class's errors (bad request line, headers too long): our page, never an echo."""
        self.close_connection = True
        try:
            self._error(int(code), HTTPStatus(int(code)).phrase)
        except Exception:  # the request could not even be parsed far enough to answer
            pass

    def log_message(self, fmt: str, *args) -> None:
        if not self.server.quiet:
            sys.stderr.write(f"{self.address_string()} - {fmt % args}\n")

    # -- responses
    def _wants_json(self) -> bool:
        headers = getattr(self, "headers", None)  # absent when the request line itself was bad
        return headers is not None and "application/json" in (headers.get("Accept") or "")

    def _send(self, status: int, body: bytes, ctype: str = "text/html; charset=utf-8", headers: dict | None = None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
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
    def _check_host(self) -> None:
        host = (self.headers.get("Host") or "").strip().lower()
        if host not in self.server.allowed_hosts:
            raise AnswerError(421, "this server does not answer for that Host")

    def _route(self) -> tuple[str, str | None, str]:
        self._check_host()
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
            if route == "a" and token is None:
                raise AnswerError(401, "unknown access token")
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

    def _read_body(self) -> bytes:
        """The request body, at most MAX_BODY bytes. A missing, negative or non-decimal Content-Length,
        chunked transfer encoding or an oversized body closes the connection after the error, so no
        header can make the server read past the limit or parse the rest as another request."""
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise AnswerError(411, "chunked bodies are not accepted; send a Content-Length")
        raw_len = (self.headers.get("Content-Length") or "").strip()
        if not raw_len.isdigit() or len(raw_len) > 9:
            self.close_connection = True
            raise AnswerError(400, "missing or invalid Content-Length (expected a decimal byte count)")
        length = int(raw_len)
        if length > MAX_BODY:
            self.close_connection = True
            raise AnswerError(413, f"form body of {length} bytes exceeds {MAX_BODY}")
        body = self.rfile.read(length)
        if len(body) != length:
            self.close_connection = True
            raise AnswerError(400, "the body ended before its Content-Length")
        return body

    def do_POST(self) -> None:  # noqa: N802
        try:
            route, token, _ = self._route()
            raw = self._read_body()  # first: whatever the route, an unread body must not become the next request
            if route != "a/answer" or token is None:
                raise AnswerError(404, f"no form at {urlsplit(self.path).path}")
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/x-www-form-urlencoded":
                raise AnswerError(400, f"expected a form (application/x-www-form-urlencoded), got {ctype or 'none'!r}")
            try:
                form = parse_qs(raw.decode("utf-8"), strict_parsing=True, max_num_fields=8, errors="strict")
            except (UnicodeDecodeError, ValueError):
                raise AnswerError(400, "malformed form data (expected pair_id=...&choice=... in UTF-8)") from None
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
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {port}")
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
