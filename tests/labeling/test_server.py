import threading

from trajhf_rl.labeling.study import Study

from .helpers import ANNOTATORS, N_SCENES, Server


def test_bad_requests_are_rejected_with_clear_errors(server, study):
    path, tokens = study
    t1, t2 = tokens["ann1"], tokens["ann2"]
    mine, theirs = server.page_pair_id(t1), server.page_pair_id(t2)
    cases = [
        ("POST", "/a/unknowntoken1/answer", {"pair_id": mine, "choice": "A"}, 401, "unknown access token"),
        ("POST", f"/a/{t1}/answer", {"pair_id": theirs, "choice": "A"}, 403, "another annotator"),
        ("POST", f"/a/{t1}/answer", {"pair_id": "f" * 24, "choice": "A"}, 404, "unknown pair id"),
        ("POST", f"/a/{t1}/answer", {"pair_id": mine[:-1] + "'", "choice": "A"}, 404, "unknown pair id"),
        ("POST", f"/a/{t1}/answer", {"pair_id": mine, "choice": "maybe"}, 400, "must be one of"),
        ("POST", f"/a/{t1}/answer", {"pair_id": mine}, 400, "'choice' must be given exactly once"),
        ("POST", f"/a/{t1}/answer", {"pair_id": mine, "choice": "A", "x": "1"}, 400, "unknown form fields"),
        ("POST", f"/a/{t1}/answer", b"pair_id=%ff%fe&choice=A", 400, "malformed form data"),
        ("POST", f"/a/{t1}/answer", b"choice=A&choice=B&pair_id=" + mine.encode(), 400, "exactly once"),
        ("POST", f"/a/{t1}/answer", b"x" * 5000, 413, "exceeds"),
        ("GET", f"/a/{t1}/nothing", None, 404, "no page"),
    ]
    for method, url, data, status, msg in cases:
        got, raw = server.request(method, url, data)
        assert got == status, (url, data, raw)
        assert msg in raw.decode(), raw
    got, raw = server.request(
        "POST", f"/a/{t1}/answer", b'{"pair_id": 1}', headers={"Content-Type": "application/json"}
    )
    assert got == 400 and b"expected a form" in raw
    assert server.answer(t1, mine, "A") == (200, {"ok": True, "answered": 1, "total": N_SCENES})
    status, body = server.answer(t1, mine, "B")  # double submit
    assert status == 409 and "already answered" in body["error"]
    assert Study(path).answer_count() == 1


def test_html_flow_redirects_to_the_next_pair(server, study):
    _, tokens = study
    t = tokens["ann3"]
    first = server.page_pair_id(t)
    status, _ = server.request("POST", f"/a/{t}/answer", {"pair_id": first, "choice": "tie"}, json_=False)
    assert status == 200  # urllib followed the 303 to the queue page
    assert server.page_pair_id(t) != first
    status, raw = server.request("GET", f"/enter?token={t}", json_=False)
    assert status == 200 and b"Pair 2 of" in raw
    assert server.request("GET", "/enter?token=nope-nope-nope", json_=False)[0] == 401


def test_concurrent_annotators_over_http(server, study):
    path, tokens = study
    results = {}

    def annotate(name):
        n = 0
        while (p := server.page_pair_id(tokens[name])) is not None:
            status, _ = server.answer(tokens[name], p, "A")
            assert status == 200
            n += 1
        results[name] = n

    threads = [threading.Thread(target=annotate, args=(a,)) for a in ANNOTATORS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == {a: N_SCENES for a in ANNOTATORS}
    assert Study(path).answer_count() == N_SCENES * len(ANNOTATORS)


def test_killed_server_loses_no_stored_answer(study):
    path, tokens = study
    t = tokens["ann1"]
    s = Server(path).start()
    stored = 0
    for _ in range(3):
        status, _ = s.answer(t, s.page_pair_id(t), "B")
        stored += status == 200
    s.kill()  # SIGKILL mid-study
    assert Study(path).answer_count() == stored == 3
    s2 = Server(path).start()
    try:
        status, raw = s2.request("GET", f"/a/{t}/progress")
        assert status == 200 and b'"answered": 3' in raw
        while (p := s2.page_pair_id(t)) is not None:
            assert s2.answer(t, p, "A")[0] == 200
        assert Study(path).answer_count() == N_SCENES
    finally:
        s2.kill()
