"""The labeling tool end to end in a real headless browser (Debian's chromium driven by Playwright).

Skipped where Playwright or chromium is missing, unless TRAJHF_REQUIRE_BROWSER=1 (set by .ci/run,
which installs both), where a missing browser fails the run instead.
"""

import os
import shutil

import pytest

from trajhf_rl.labeling.study import Study

from .helpers import N_SCENES, Server

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _chromium() -> str | None:
    return os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser():
    required = os.environ.get("TRAJHF_REQUIRE_BROWSER") == "1"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if required:
            pytest.fail("playwright is not installed (pip install playwright)")
        pytest.skip("playwright is not installed")
    path = _chromium()
    if path is None:
        if required:
            pytest.fail("chromium is not installed (apt-get install chromium)")
        pytest.skip("chromium is not installed")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _progress(page) -> str:
    return page.inner_text("#progress")


def _answer_by(page, how: str, url: str) -> None:
    if how in ("a", "t", "b"):
        page.wait_for_selector('body[data-keys="ready"]')  # keys answer 300 ms after the page loads
    with page.expect_navigation(url=url):
        if how in ("a", "t", "b"):
            page.keyboard.press(how)
        else:
            page.click(f"#btn-{how}")


def test_annotator_completes_a_study_with_keys_and_buttons(browser, study):
    path, tokens = study
    server = Server(path).start()
    try:
        page = browser.new_page()
        url = f"{server.url}/a/{tokens['ann1']}"
        page.goto(url)
        assert "aggressive" in page.inner_text("h1")
        assert "Which plan is sportier?" in page.inner_text(".instruction")
        assert _progress(page) == f"Pair 1 of {N_SCENES} (0 answered)"
        html = page.content()
        assert "model-alpha" not in html and "model-beta" not in html and "runs/alpha" not in html  # blind
        # the legend's colours are the colours the two plans are drawn in
        stroke_a = page.get_attribute("svg .plan-a", "stroke")
        stroke_b = page.get_attribute("svg .plan-b", "stroke")
        assert stroke_a != stroke_b
        assert stroke_a.lower() in page.get_attribute("#legend-a", "style").lower()
        sequence = ["a", "tie", "b", "t", "a", "b"]
        for i, how in enumerate(sequence):
            assert _progress(page).startswith(f"Pair {i + 1} of {N_SCENES}")
            _answer_by(page, how, url)
        assert "All done" in page.inner_text("h1")
        st = Study(path)
        assert st.answer_count() == N_SCENES
        con = st.connect()
        choices = [r[0] for r in con.execute("SELECT choice FROM answers ORDER BY id")]
        con.close()
        assert choices == ["A", "tie", "B", "tie", "A", "B"]
    finally:
        server.kill()


def test_double_key_press_counts_once(browser, study):
    path, tokens = study
    server = Server(path).start()
    try:
        page = browser.new_page()
        url = f"{server.url}/a/{tokens['ann2']}"
        page.goto(url)
        page.wait_for_selector('body[data-keys="ready"]')
        with page.expect_navigation(url=url):
            page.keyboard.press("a")
            page.keyboard.press("a")  # a second press, on this page or within 300 ms of the next: ignored
        page.wait_for_load_state()
        assert Study(path).answer_count() == 1
        assert _progress(page).startswith(f"Pair 2 of {N_SCENES}")
    finally:
        server.kill()


def test_concurrent_annotators_see_only_their_own_queue(browser, study):
    path, tokens = study
    server = Server(path).start()
    try:
        ctx = {name: browser.new_context() for name in ("ann1", "ann2", "ann3")}
        pages = {name: c.new_page() for name, c in ctx.items()}
        urls = {name: f"{server.url}/a/{tokens[name]}" for name in pages}
        for name, page in pages.items():
            page.goto(urls[name])
        # interleave: ann1 answers 3, ann2 answers 1, ann3 answers 2, in rounds
        plan = {"ann1": 3, "ann2": 1, "ann3": 2}
        for r in range(3):
            for name, page in pages.items():
                if r < plan[name]:
                    _answer_by(page, "b", urls[name])
        for name, page in pages.items():
            assert _progress(page) == f"Pair {plan[name] + 1} of {N_SCENES} ({plan[name]} answered)"
        st = Study(path)
        j = st.judgements()
        assert {n: len(j[n]) for n in plan} == plan
        assert st.answer_count() == sum(plan.values())
        for c in ctx.values():
            c.close()
    finally:
        server.kill()


def test_server_killed_mid_study_resumes_where_the_annotator_was(browser, study):
    path, tokens = study
    server = Server(path).start()
    page = browser.new_page()
    url = f"{server.url}/a/{tokens['ann4']}"
    page.goto(url)
    _answer_by(page, "a", url)
    _answer_by(page, "b", url)
    server.kill()
    assert Study(path).answer_count() == 2
    server = Server(path).start()
    try:
        url = f"{server.url}/a/{tokens['ann4']}"
        page.goto(url)
        assert _progress(page) == f"Pair 3 of {N_SCENES} (2 answered)"
        for _ in range(N_SCENES - 2):
            _answer_by(page, "tie", url)
        assert "All done" in page.inner_text("h1")
        assert Study(path).answer_count() == N_SCENES
    finally:
        server.kill()
