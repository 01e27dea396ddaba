"""Real Chromium (Debian's, headless, via Playwright): a ROS 2 bag written by mcap_ros2's writer is ingested and
plays in the annotator page at the source resolution, every camera on the same frame, stepping frame-exact;
its WebM video plays under the page's own Content-Security-Policy."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lorel.data.episode import EpisodeReader
from lorel.data.ros2 import convert_bags

from .bags import options, write_bag

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
pytestmark = [pytest.mark.browser, pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")]


@pytest.fixture
def live(tmp_path, sqlite_template):
    import shutil

    from app.db import Store
    from app.ingest import ingest_folder
    from app.main import create_app
    from app.users import add_user
    from tests.service.conftest import LiveServer, make_settings

    write_bag(tmp_path / "bags" / "run1")
    convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    shutil.copy(sqlite_template, tmp_path / "lorel.db")
    store = Store(make_settings(f"sqlite:///{tmp_path / 'lorel.db'}", tmp_path / "data"))
    rep = ingest_folder(store, tmp_path / "eps", dataset="robot", progress=False)
    assert rep.added == 1, rep.problems
    with store.writing() as s:
        _, token = add_user(s, "ann")
    with LiveServer(create_app(store.settings, store)) as srv:
        yield srv, token, tmp_path / "eps" / "run1.mcap"
    store.dispose()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def _pixels(page, x, y):
    """RGB at (x, y) of every camera canvas (in canvas pixels, i.e. the source resolution)."""
    return page.evaluate("([x, y]) => [...document.querySelectorAll('#views canvas')].map((c) => "
                         "[...c.getContext('2d').getImageData(x, y, 1, 1).data.slice(0, 3)])", [x, y])


def _frame(page) -> int:
    return int(page.get_attribute("#views", "data-frame"))


def test_bag_plays_at_source_resolution_all_cameras_in_sync(live, browser, output_dir):
    srv, token, mcap = live
    with EpisodeReader(mcap) as r:
        truth = [[cv2.cvtColor(cv2.imdecode(np.frombuffer(r.source_frame(c, i)[1], np.uint8), cv2.IMREAD_COLOR),
                               cv2.COLOR_BGR2RGB) for i in range(r.num_frames)] for c in r.cameras]
        n = r.num_frames
    errors: list[str] = []
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    page = ctx.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(f"{srv.url}/annotate#token={token}")
    page.wait_for_selector("#views[data-resolution=source] canvas", timeout=30_000)
    sizes = page.evaluate("[...document.querySelectorAll('#views canvas')].map((c) => [c.width, c.height, "
                          "c.dataset.source])")
    assert sizes == [[640, 480, "640x480"], [320, 240, "320x240"]]
    assert not page.is_hidden("#view-toggle")
    page.wait_for_function("Number(document.querySelector('#views').dataset.frame) >= 3", timeout=15_000)
    page.keyboard.press("k")  # pause
    page.keyboard.press("Home")
    assert _frame(page) == 0
    for k in range(6):
        if k:
            page.keyboard.press("ArrowRight")
        assert _frame(page) == k  # one key, one frame
        front, wrist = _pixels(page, 100, 100)
        # Every camera shows frame k: the canvas holds the recorded image (browser and OpenCV JPEG decoders
        # may differ by a level or two), and the raw wrist camera (uniform value i) agrees with the front's
        # left half (level 2*i) on which message was taken.
        assert np.abs(np.asarray(front) - truth[0][k][100, 100]).max() <= 4, (k, front)
        assert wrist == list(truth[1][k][100, 100])
        assert abs(front[0] - 2 * wrist[0]) <= 4
    page.keyboard.press("End")
    assert _frame(page) == n - 1
    assert np.abs(np.asarray(_pixels(page, 10, 10)[0]) - truth[0][n - 1][10, 10]).max() <= 4
    page.screenshot(path=str(output_dir / "robot_annotate_source.png"))

    # The training view stays the model resolution, on request.
    page.check("#model-view")
    page.wait_for_selector("#views[data-resolution=model]")
    w = page.evaluate("document.querySelector('#views canvas').width")
    assert w % 64 == 0 and _frame(page) == n - 1
    assert not errors, errors
    ctx.close()


def test_episode_video_plays_in_chromium_under_the_page_csp(live, browser):
    srv, token, _ = live
    ctx = browser.new_context()  # no CSP bypass: media-src must admit the blob the page makes
    page = ctx.new_page()
    page.goto(f"{srv.url}/annotate")
    script = """async ([url, token]) => {
      const res = await fetch(url, { headers: { Authorization: `Bearer ${token}` } });
      if (!res.ok) return { status: res.status };
      const type = res.headers.get('content-type');
      const blob = await res.blob();
      const v = document.createElement('video');
      v.muted = true;
      document.body.append(v);
      return await new Promise((done) => {
        v.onloadeddata = () => done({ ok: true, type, readyState: v.readyState, w: v.videoWidth, h: v.videoHeight,
                                      duration: v.duration });
        v.onerror = () => done({ ok: false, type, code: v.error && v.error.code });
        setTimeout(() => done({ ok: false, type, timeout: true, readyState: v.readyState }), 15000);
        v.src = URL.createObjectURL(blob);
      });
    }"""
    me = page.evaluate("async (t) => (await fetch('/api/tasks/next', {method: 'POST', headers: "
                       "{Authorization: `Bearer ${t}`, 'Content-Type': 'application/json'}, body: '{}'})).json()", token)
    ep = me["task"]["episode"]
    assert ep["source_resolution"] == {"front": [640, 480], "wrist": [320, 240]}
    src = page.evaluate(script, [ep["video_url"], token])
    assert src["ok"] and src["type"] == "video/webm" and src["readyState"] >= 2, src
    assert (src["w"], src["h"]) == (1280, 480)  # two cameras side by side at the front camera's resolution
    assert abs(src["duration"] - ep["num_frames"] / ep["playback_fps"]) < 0.3
    model = page.evaluate(script, [ep["video_url"] + "?resolution=model&camera=wrist", token])
    assert model["ok"] and model["readyState"] >= 2 and (model["w"], model["h"]) == (256, 256), model
    assert page.evaluate(script, [ep["video_url"] + "?camera=nope", token]) == {"status": 422}
    ctx.close()
