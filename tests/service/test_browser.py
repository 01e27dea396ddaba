"""Real browser (Debian Chromium, headless, via Playwright): an annotator watches and labels with the keyboard,
an admin filters out the 'did nothing' label and exports; the snapshot has the expected rows. Screenshots go
to test-output/."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from sqlalchemy import select

from .conftest import LiveServer, bearer, make_settings, seed

CHROMIUM = "/usr/bin/chromium"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")]
SCRIPT_LABEL = '<script>window.__pwned = 1</script><img src=x onerror="window.__pwned=2">'


@pytest.fixture
def live(tmp_path, sqlite_template, small_episode_dir):
    from fastapi.testclient import TestClient

    from app.db import Store
    from app.main import create_app

    shutil.copy(sqlite_template, tmp_path / "lorel.db")
    store = Store(make_settings(f"sqlite:///{tmp_path / 'lorel.db'}", tmp_path / "data"))
    sd = seed(store, small_episode_dir, annotators=2)
    app = create_app(store.settings, store)
    with TestClient(app) as c:  # another annotator's label with markup in it, typed in before
        t = c.post("/api/tasks/next", headers=bearer(sd.annotator_tokens[1])).json()["task"]
        r = c.post(f"/api/assignments/{t['assignment_id']}/submit", headers=bearer(sd.annotator_tokens[1]),
                   json={"instruction": SCRIPT_LABEL})
        assert r.status_code == 201
    with LiveServer(app) as srv:
        yield srv, sd
    store.dispose()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


def _frame(page) -> int:
    return int(page.get_attribute("#views", "data-frame"))


def _episode(page) -> str:
    return page.evaluate("document.body.dataset.episode || ''")


def test_annotate_then_review_and_export(live, browser, output_dir):
    from app.models import Annotation, Annotator
    from lorel.data.snapshot import Snapshot

    srv, sd = live
    errors: list[str] = []
    dialogs: list[str] = []
    # The pages' CSP forbids eval, which Playwright's wait_for_function needs; escaping is checked without the
    # CSP's help (an injected handler would run and set window.__pwned).
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    page = ctx.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))

    # --- annotator ---------------------------------------------------------------------------------------------
    page.goto(f"{srv.url}/annotate#token={sd.annotator_tokens[0]}")
    page.wait_for_selector("#views canvas")
    assert "token" not in page.url  # the token leaves the address bar
    page.wait_for_function("Number(document.querySelector('#views').dataset.frame) >= 3", timeout=10_000)
    seen = {_frame(page)}
    for _ in range(10):
        page.wait_for_timeout(80)
        seen.add(_frame(page))
    assert len(seen) >= 3, f"the video does not advance: frames {seen}"

    # Crisp upscaling: each source pixel is a uniform block of the canvas (nearest neighbour, no smoothing).
    crisp = page.evaluate("""() => {
        const c = document.querySelector('#views canvas'); const s = c.width / 64;
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let bad = 0;
        for (let y = 0; y < 64; y += 3) for (let x = 0; x < 64; x += 3) {
          const i0 = ((y * s) * c.width + x * s) * 4, i1 = ((y * s + s - 1) * c.width + x * s + s - 1) * 4;
          for (let k = 0; k < 3; k++) if (d[i0 + k] !== d[i1 + k]) bad++; }
        return {scale: s, bad}; }""")
    assert crisp["scale"] >= 4 and crisp["bad"] == 0, crisp

    kb = page.keyboard
    kb.press("Space")  # pause
    f0 = _frame(page)
    page.wait_for_timeout(400)
    assert _frame(page) == f0
    kb.press("Home")
    assert _frame(page) == 0
    kb.press("ArrowRight")
    kb.press("ArrowRight")
    assert _frame(page) == 2
    kb.press("ArrowLeft")
    assert _frame(page) == 1
    kb.press("End")
    assert _frame(page) == 20
    kb.press("]")
    assert page.input_value("#speed") == "2"
    kb.press("[")
    kb.press("[")
    assert page.input_value("#speed") == "0.5"
    kb.press("l")
    assert not page.is_checked("#loop")
    kb.press("l")
    kb.press("k")  # play again
    page.wait_for_function("document.querySelector('#b-play').textContent === 'Pause'")

    first = _episode(page)
    kb.press("t")
    kb.type("open the drawer")
    assert page.input_value("#instruction") == "open the drawer"
    kb.press("Enter")
    page.wait_for_function(f"document.body.dataset.episode && document.body.dataset.episode !== '{first}'")
    page.wait_for_function("document.querySelector('#progress-text').textContent.startsWith('1 labelled')")
    assert page.input_value("#instruction") == ""
    page.wait_for_function("Number(document.querySelector('#views').dataset.frame) >= 4")
    kb.press("t")
    kb.type("move the white mug down")
    kb.press("Escape")
    page.screenshot(path=str(output_dir / "service_annotate.png"), full_page=True)
    page.fill("#instruction", "")
    kb.press("Escape")  # fill() focused the text box; leave it so 'n' is a shortcut

    second = _episode(page)
    kb.press("n")  # the robot did nothing
    page.wait_for_function(f"document.body.dataset.episode !== '{second}'")
    page.wait_for_function("document.querySelector('#progress-text').textContent.startsWith('2 labelled')")

    with sd.store.read() as s:
        mine = s.execute(select(Annotation.text, Annotation.did_nothing, Annotation.episode_id)
                         .join(Annotator).where(Annotator.name == "annotator0").order_by(Annotation.id)).all()
    assert [(t, dn) for t, dn, _ in mine] == [("open the drawer", False), ("", True)]
    assert [str(e) for *_, e in mine] == [first, second]

    # --- admin -------------------------------------------------------------------------------------------------
    admin = ctx.new_page()
    admin.on("pageerror", lambda e: errors.append(str(e)))
    admin.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    admin.goto(f"{srv.url}/admin#token={sd.admin_token}")
    admin.wait_for_selector("[data-dataset='sim']")
    assert "2 with 0" not in admin.inner_text("[data-dataset='sim']")
    assert "6 with 0 · 1 with 1 · 1 with 2" in admin.inner_text("[data-dataset='sim']")
    admin.screenshot(path=str(output_dir / "service_admin_datasets.png"), full_page=True)
    admin.click("button[data-tab=annotations]")
    admin.wait_for_selector("#ann-table tbody tr[data-id]")
    assert admin.locator("#ann-table tbody tr[data-id]").count() == 3
    cell = admin.locator("#ann-table td.text", has_text="__pwned").first
    assert cell.text_content() == SCRIPT_LABEL  # shown as typed, as text
    assert cell.locator("script, img").count() == 0
    assert admin.evaluate("window.__pwned === undefined")

    admin.select_option("#filters select[name=flag]", "did_nothing")
    admin.click("#f-apply")
    admin.wait_for_function("document.querySelectorAll('#ann-table tbody tr[data-id]').length === 1")
    admin.click("#sel-all-matching")
    admin.wait_for_function("document.querySelector('#sel-count').textContent === '1 selected'")
    admin.fill("#reason", "robot did nothing")
    admin.click("#b-exclude")
    admin.wait_for_selector("#ann-table tbody tr.excluded")
    admin.select_option("#filters select[name=flag]", "")
    admin.click("#f-apply")
    admin.wait_for_function("document.querySelectorAll('#ann-table tbody tr[data-id]').length === 3")
    admin.screenshot(path=str(output_dir / "service_admin_annotations.png"), full_page=True)

    admin.click("button[data-tab=stats]")
    admin.wait_for_selector("#chart .bar")
    admin.wait_for_selector("#annotators-table tbody tr")
    admin.screenshot(path=str(output_dir / "service_admin_stats.png"), full_page=True)

    admin.click("button[data-tab=export]")
    admin.select_option("#export-form select[name=episodes]", "labelled")
    admin.fill("#export-form input[name=name]", "browser-export")
    admin.click("#b-export")
    admin.wait_for_selector("#export-result:not(.hidden)")
    admin.wait_for_selector("#exports-table tbody tr")
    admin.screenshot(path=str(output_dir / "service_admin_export.png"), full_page=True)
    path = admin.get_attribute("#export-result", "data-path")

    snap = Snapshot(path)
    snap.verify()
    from app.export import export_names

    alias = export_names(sd.store, {i: f"annotator{k}" for k, i in enumerate(sd.annotator_ids)})  # pseudonyms
    rows = sorted((lab["instruction"], lab["annotator"], lab["did_nothing"]) for lab in snap.labels)
    assert rows == sorted([("open the drawer", alias[sd.annotator_ids[0]], False),
                           (SCRIPT_LABEL, alias[sd.annotator_ids[1]], False)])
    # Episodes that already have a label are handed out first, so both kept labels are on one episode; the
    # 'did nothing' episode has no kept label left and is not in an export of labelled episodes.
    assert len(snap) == 1 and snap.manifest["store"]["exported_by"] == "boss"
    assert snap.manifest["filters"]["episodes"] == "labelled"
    assert not dialogs, dialogs
    assert not errors, errors
    ctx.close()


def test_crowd_worker_gets_a_completion_code(live, browser, output_dir):
    """A Mechanical Turk worker arrives with the platform's parameters, labels the study's goal, gets the code."""
    import httpx

    srv, sd = live
    r = httpx.post(f"{srv.url}/api/admin/studies", headers=bearer(sd.admin_token),
                   json={"name": "hit-1", "platform": "mturk", "episodes_per_worker": 2, "completion_code": "THANKS42"})
    key = r.json()["key"]
    ctx = browser.new_context(viewport={"width": 1100, "height": 800}, bypass_csp=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    q = f"study={key}&hitId=H1&turkSubmitTo=https%3A%2F%2Fworkersandbox.mturk.com&workerId=AWORKER7"
    page.goto(f"{srv.url}/annotate?{q}&assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE")
    page.wait_for_selector("#preview:not(.hidden)")  # MTurk's preview: nothing is leased yet
    page.goto(f"{srv.url}/annotate?{q}&assignmentId=ASG9")
    page.wait_for_selector("#views canvas")
    assert "0 of 2" in page.inner_text("#progress-text")
    first = _episode(page)
    page.keyboard.press("t")
    page.keyboard.type("push the black mug to the right")
    page.keyboard.press("Enter")
    page.wait_for_function(f"document.body.dataset.episode !== '{first}'")
    assert page.inner_text("#progress-text").startswith("1 of 2")
    page.keyboard.press("c")  # can't tell
    page.wait_for_selector("#done:not(.hidden)")
    assert page.inner_text("#done-code") == "THANKS42"
    form = page.locator("#done-return form")
    assert form.get_attribute("action") == "https://workersandbox.mturk.com/mturk/externalSubmit"
    assert form.locator("input[name=assignmentId]").get_attribute("value") == "ASG9"
    page.screenshot(path=str(output_dir / "service_crowd_done.png"))
    users = httpx.get(f"{srv.url}/api/admin/users", headers=bearer(sd.admin_token)).json()
    worker = next(u for u in users if u["external_worker_id"] == "AWORKER7")
    assert (worker["platform"], worker["labels"]) == ("mturk", 2)
    # A new tab of the same browser signs in again with the secret it kept; another browser with the same
    # worker id (someone who knows it) is refused.
    tab = ctx.new_page()
    tab.goto(f"{srv.url}/annotate?{q}&assignmentId=ASG9")
    tab.wait_for_selector("#done:not(.hidden)")
    assert tab.inner_text("#done-code") == "THANKS42"
    other = browser.new_context(bypass_csp=True).new_page()
    other.goto(f"{srv.url}/annotate?{q}&assignmentId=ASG9")
    other.wait_for_selector("#toast")
    other.wait_for_function("document.querySelector('#toast').textContent.includes('another browser')")
    assert other.locator("#views canvas").count() == 0
    other.context.close()
    assert not errors, errors
    ctx.close()
