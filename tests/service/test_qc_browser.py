"""The admin page's Checks tab and LeRobot button in real Chromium (headless, via Playwright): flagged labels
sorted by a column click with each episode's first and last frames drawn beside the text, each annotator's
gold agreement, a study's options saved, an export written as a LeRobot dataset. Screenshot in test-output/."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from .conftest import LiveServer, bearer, make_settings, seed
from .qc_fixtures import reward_run  # noqa: F401 (a fixture)
from .test_browser import CHROMIUM, browser  # noqa: F401 (a fixture)

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")]

TEXTS = ["open drawer", "close drawer", "turn faucet left", "move white mug up", "move black mug right",
         "do the task"]


@pytest.fixture
def checked(tmp_path, sqlite_template, small_episode_dir, reward_run):  # noqa: F811
    from fastapi.testclient import TestClient

    from app.db import Store
    from app.main import create_app
    from app.qc import score_labels

    shutil.copy(sqlite_template, tmp_path / "lorel.db")
    store = Store(make_settings(f"sqlite:///{tmp_path / 'lorel.db'}", tmp_path / "data"))
    sd = seed(store, small_episode_dir, annotators=1, procedural=True)
    app = create_app(store.settings, store)
    with TestClient(app) as c:
        admin = bearer(sd.admin_token)
        # gold: two episodes, a study that serves only gold, one worker who labels both
        assert c.post("/api/admin/gold", headers=admin, json={"dataset_id": sd.dataset_id, "count": 2}).status_code == 200
        st = c.post("/api/admin/studies", headers=admin, json={"name": "pilot", "dataset_id": sd.dataset_id}).json()
        c.patch(f"/api/admin/studies/{st['study']['id']}/checks", headers=admin, json={"gold_rate": 1.0})
        tok = bearer(c.post("/api/crowd/session", json={"study": st["key"], "worker_id": "PW1"}).json()["token"])
        for text in TEXTS:
            t = c.post("/api/tasks/next", headers=tok).json()["task"]
            assert c.post(f"/api/assignments/{t['assignment_id']}/submit", headers=tok,
                          json={"instruction": text}).status_code == 201
        ex = c.post("/api/admin/exports", headers=admin, json={"dataset_id": sd.dataset_id, "name": "snap-1",
                                                                "filters": {"episodes": "labelled"}})
        assert ex.status_code == 201, ex.text
    rep = score_labels(store, reward_run, others=4, progress=False)
    assert rep.scored == len(TEXTS)
    with LiveServer(app) as srv:
        yield srv, sd, ex.json()
    store.dispose()


def _column(page, index: int) -> list[float]:
    return [float(x) for x in page.eval_on_selector_all(
        f"#qc-table tbody tr td:nth-child({index})", "tds => tds.map(t => t.textContent)")]


def test_checks_tab_sorts_flagged_labels_with_frames_and_shows_gold_agreement(checked, browser, output_dir):  # noqa: F811
    srv, sd, export = checked
    errors: list[str] = []
    ctx = browser.new_context(viewport={"width": 1280, "height": 1000}, bypass_csp=True)
    page = ctx.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(f"{srv.url}/admin#token={sd.admin_token}")
    page.click("#tabs button[data-tab=checks]")
    page.wait_for_selector("#gold-table tbody tr[data-annotator]")
    # threshold 1, margin 1: every scored label is flagged (a sigmoid is below 1)
    page.fill("#qc-threshold", "1")
    page.fill("#qc-margin", "1")
    page.click("#qc-load")
    page.wait_for_function(f"document.querySelectorAll('#qc-table tbody tr[data-id]').length === {len(TEXTS)}")
    assert f"{len(TEXTS)} of {len(TEXTS)} scored labels flagged" in page.text_content("#qc-summary")
    own = _column(page, 5)
    assert own == sorted(own)
    page.click("#qc-table th[data-sort=own_score]")  # the sorted column again: descending
    page.wait_for_function("document.querySelector('#qc-table th[data-sort=own_score]').dataset.dir === 'desc'")
    page.wait_for_function(f"document.querySelectorAll('#qc-table tbody tr[data-id]').length === {len(TEXTS)}")
    assert _column(page, 5) == sorted(own, reverse=True)
    page.click("#qc-table th[data-sort=gap]")
    page.wait_for_function("document.querySelector('#qc-table th[data-sort=gap]').dataset.dir === 'asc'")
    gaps = _column(page, 7)
    assert gaps == sorted(gaps)
    texts = page.eval_on_selector_all("#qc-table tbody td.text", "tds => tds.map(t => t.textContent)")
    assert sorted(texts) == sorted(TEXTS)
    # first and last frames, drawn from the episode's sheet: two 64x64 tiles at 2x, not blank
    page.wait_for_function(f"document.querySelectorAll('canvas.ends[data-drawn]').length === {len(TEXTS)}")
    size, lit = page.eval_on_selector("canvas.ends", """c => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] + d[i + 1] + d[i + 2] > 0) n++;
        return [[c.width, c.height], n / (c.width * c.height)]; }""")
    assert size == [2 * 64 * 2 + 4, 64 * 2] and lit > 0.9

    # gold agreement: the worker labelled both gold episodes
    row = page.text_content("#gold-table tbody tr[data-annotator]")
    assert "PW1" in row and "active" in row
    assert page.text_content("#gold-count") == "2 gold episodes"
    # a pause threshold above any similarity pauses the worker, shown at once
    page.fill("#study-checks input[name=gold_pause_below]", "1")
    page.fill("#study-checks input[name=gold_min_labels]", "1")
    page.click("#study-checks button[type=submit]")
    page.wait_for_function("document.querySelector('#sc-now').textContent.includes('pause below 1')")
    page.wait_for_selector("#gold-table tbody tr.excluded")
    assert "paused" in page.text_content("#gold-table tbody tr[data-annotator]")
    page.screenshot(path=str(output_dir / "admin_checks.png"), full_page=True)

    # the export as a LeRobot dataset
    page.click("#tabs button[data-tab=export]")
    page.click(f"#exports-table button[data-export='{export['id']}']")
    page.wait_for_function("document.querySelector('#export-result').textContent.includes('created')")
    res = json.loads(page.text_content("#export-result"))
    assert res["created"] is True and Path(res["out"], "meta", "info.json").is_file()
    assert res["out"] == export["path"] + "-lerobot"
    assert not errors, errors
    ctx.close()
