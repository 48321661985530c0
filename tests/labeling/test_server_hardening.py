"""The labeling server against hostile and careless clients: no header bypasses the body limit, no
request body is echoed, silent clients time out, connections are bounded, files are private."""

import os
import socket
import stat
import threading
import time

import pytest

from trajhf_rl.labeling.server import MAX_BODY, StudyServer
from trajhf_rl.labeling.study import Study, StudyError

from .helpers import make_study


@pytest.fixture()
def live(tmp_path, highway_scenes):
    """An in-process server with a short request deadline, 3 handler threads and 3 open connections."""
    path = tmp_path / "study"
    tokens = make_study(path, highway_scenes, n=3, annotators=["ann1", "ann2"])
    srv = StudyServer(("127.0.0.1", 0), Study(path), timeout_s=0.6, max_connections=3, max_open=3, max_per_peer=3)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv, tokens, path
    srv.shutdown()
    srv.server_close()


def raw(srv, data: bytes, *, read_timeout=5.0, keep_open=False):
    """Send raw bytes, return everything the server sends back until it closes (or read_timeout)."""
    s = socket.create_connection(srv.server_address[:2], timeout=read_timeout)
    s.sendall(data)
    out = b""
    t0 = time.time()
    try:
        while time.time() - t0 < read_timeout:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
            if not keep_open and b"\r\n\r\n" in out:
                head, _, body = out.partition(b"\r\n\r\n")
                n = [int(h.split(b":")[1]) for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")]
                if n and len(body) >= n[0]:
                    break
    except TimeoutError:
        pass
    finally:
        s.close()
    return out


def host(srv) -> bytes:
    return f"Host: 127.0.0.1:{srv.server_address[1]}\r\n".encode()


def test_negative_content_length_is_refused_without_reading(live):
    srv, tokens, _ = live
    fake = "A" * 22
    t0 = time.time()
    req = (
        f"POST /a/{fake}/answer HTTP/1.1\r\n".encode()
        + host(srv)
        + b"Content-Type: application/x-www-form-urlencoded\r\nContent-Length: -1\r\n\r\n"
        + b"x" * 100_000
    )
    out = raw(srv, req)
    assert out.startswith(b"HTTP/1.1 400") and b"invalid Content-Length" in out
    assert time.time() - t0 < 3  # answered at once, not after reading to EOF
    line = f"POST /a/{fake}/answer HTTP/1.1\r\n".encode() + host(srv)
    for bad in (b"+12", b"1e3", b"0x10", b"99999999999"):
        r = raw(srv, line + b"Content-Length: " + bad + b"\r\n\r\n")
        assert r.startswith(b"HTTP/1.1 4"), (bad, r[:60])
    chunked = raw(srv, line + b"Transfer-Encoding: chunked\r\n\r\n")
    assert chunked.startswith(b"HTTP/1.1 411")


def test_bodies_are_never_echoed(live):
    srv, tokens, _ = live
    t = tokens["ann1"]
    marker = b"%ff%feECHO-MARKER" * 100
    body = marker[:MAX_BODY]
    req = (
        f"POST /a/{t}/answer HTTP/1.1\r\n".encode()
        + host(srv)
        + b"Content-Type: application/x-www-form-urlencoded\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    out = raw(srv, req)
    assert out.startswith(b"HTTP/1.1 400") and b"ECHO-MARKER" not in out and len(out) < 4000


def test_unread_body_after_413_is_not_the_next_request(live):
    srv, tokens, _ = live
    smuggled = b"GET /healthz HTTP/1.1\r\n" + host(srv) + b"\r\n"
    body = smuggled + b"x" * (MAX_BODY + 10 - len(smuggled))
    req = (
        f"POST /a/{tokens['ann1']}/answer HTTP/1.1\r\n".encode()
        + host(srv)
        + b"Content-Type: application/x-www-form-urlencoded\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    out = raw(srv, req, keep_open=True, read_timeout=2.0)
    assert out.startswith(b"HTTP/1.1 413") and out.count(b"HTTP/1.1 ") == 1
    assert b"Connection: close" in out


def test_silent_clients_time_out_and_connections_are_bounded(live):
    srv, _, _ = live
    idle = [socket.create_connection(srv.server_address[:2]) for _ in range(3)]
    for s in idle:
        s.sendall(b"GET /healthz HTTP/1.1\r\n")  # a partial request, then silence
    time.sleep(0.2)
    fourth = raw(srv, b"GET /healthz HTTP/1.1\r\n" + host(srv) + b"\r\n")
    assert fourth.startswith(b"HTTP/1.1 503")  # every open-connection slot is held by a silent client
    time.sleep(1.0)  # past the 0.6 s request deadline: the silent clients are dropped
    for s in idle:
        s.settimeout(2)
        assert s.recv(100) == b""  # closed by the server
        s.close()
    ok = raw(srv, b"GET /healthz HTTP/1.1\r\n" + host(srv) + b"\r\n")
    assert ok.startswith(b"HTTP/1.1 200")


def test_queue_without_token_and_foreign_host(live):
    srv, _, _ = live
    out = raw(srv, b"GET /a HTTP/1.1\r\n" + host(srv) + b"\r\n")
    assert out.startswith(b"HTTP/1.1 401")
    foreign = raw(srv, b"GET /healthz HTTP/1.1\r\nHost: evil.example\r\n\r\n")
    assert foreign.startswith(b"HTTP/1.1 421")
    ok = raw(srv, b"GET / HTTP/1.1\r\n" + host(srv) + b"\r\n")
    for h in (b"Content-Security-Policy: default-src 'none'", b"X-Frame-Options: DENY", b"Referrer-Policy"):
        assert h in ok


def test_study_files_are_private_and_a_lost_database_is_not_recreated(tmp_path, highway_scenes):
    path = tmp_path / "s"
    make_study(path, highway_scenes, n=2, annotators=["a1"])
    for name in ("study.sqlite", "tokens.json"):
        assert stat.S_IMODE(os.stat(path / name).st_mode) == 0o600, name
    os.remove(path / "study.sqlite")
    with pytest.raises(StudyError, match="study.sqlite is missing"):
        Study(path).answer_count()
    assert not (path / "study.sqlite").exists()
