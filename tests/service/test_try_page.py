"""The try page (/try) and its simulation routes, against a real `lorel serve --demo` process planning with the
exported 16-bit demo models; the page in real Chromium (headless, via Playwright). Screenshots go to
test-output/."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from .demo_fixtures import demo_models, demo_runs, demo_server, demo_text_cache  # noqa: F401

CHROMIUM = "/usr/bin/chromium"
SMALL = {"samples": 12, "iterations": 2}


def _h(token):
    return {"Authorization": f"Bearer {token}"}


def _img(b64: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))).convert("RGB"))


def _rollout(seed, task, actions):
    """The same scene and actions stepped here, independently of the service."""
    from lorel.envs import TASKS, LorelTabletopEnv

    env = LorelTabletopEnv(max_episode_steps=10**9)
    opts = {"layout": TASKS[task].start(np.random.default_rng(seed))} if task else None
    obs, info = env.reset(seed=seed, options=opts)
    first, s0 = obs["image"], info["state"]
    for a in actions:
        obs, *_ = env.step(np.asarray(a, np.float32))
    env.close()
    return first, obs["image"], s0, obs["state"]


def test_scene_is_the_simulator_at_a_seed(demo_server):
    base, token, _, links = demo_server
    a = httpx.get(f"{base}/api/demo/scene", params={"seed": 5, "task": "open_drawer"}, headers=_h(token)).json()
    first, *_ = _rollout(5, "open_drawer", [])
    assert a["cameras"] == ["lorel_front"] and a["image_size"] == 64 and a["task"] == "open_drawer"
    assert np.array_equal(_img(a["images"][0]), first[0])
    b = httpx.get(f"{base}/api/demo/scene", params={"seed": 6}, headers=_h(token)).json()
    assert b["task"] is None and not np.array_equal(_img(b["images"][0]), first[0])
    assert a["tasks"]["open_drawer"] == "open drawer" and "open drawer" in a["examples"]
    r = httpx.get(f"{base}/api/demo/scene", params={"task": "fly"}, headers=_h(token))
    assert r.status_code == 422 and "fly" in r.json()["detail"]
    assert httpx.get(f"{base}/api/demo/scene").status_code == 401
    annotator = links["annotator"].split("#token=")[1]
    assert httpx.get(f"{base}/api/demo/scene", headers=_h(annotator)).status_code == 403


def test_a_plan_executed_in_the_simulator_with_its_video(demo_server):
    base, token, _, _ = demo_server
    scene = httpx.get(f"{base}/api/demo/scene", params={"seed": 3, "task": "open_drawer"}, headers=_h(token)).json()
    plan = httpx.post(f"{base}/api/plan", headers=_h(token), timeout=120,
                      json={"instruction": "open drawer", "images": scene["images"], "options": SMALL}).json()
    body = {"seed": 3, "task": "open_drawer", "actions": plan["actions"], "instruction": "Open  drawer"}
    ex = httpx.post(f"{base}/api/demo/execute", json=body, headers=_h(token), timeout=60)
    assert ex.status_code == 200, ex.text
    ex = ex.json()
    _, last, s0, s_t = _rollout(3, "open_drawer", plan["actions"])
    assert ex["frames"] == 21 and np.array_equal(_img(ex["final_images"][0]), last[0])
    from lorel.envs import TASKS

    want = {k: t.success(s0, s_t) for k, t in TASKS.items()}
    assert {o["task"]: o["success"] for o in ex["outcomes"]} == want
    assert ex["instruction_task"] == "open_drawer" and ex["simulator_label"]
    v = httpx.get(base + ex["video"], headers=_h(token))
    assert v.status_code == 200 and v.headers["content-type"] == "video/webm" and v.content[:4] == b"\x1a\x45\xdf\xa3"
    import cv2

    path = Path(__file__).resolve().parents[2] / "test-output" / "try-rollout.webm"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(v.content)
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 21  # the scene and each of the 20 actions
    again = httpx.post(f"{base}/api/demo/execute", json=body, headers=_h(token), timeout=60).json()
    assert again["video"] == ex["video"]  # same scene, same actions: one cached file
    assert httpx.get(base + ex["video"]).status_code == 401
    assert httpx.get(f"{base}/api/demo/videos/{'0' * 32}.webm", headers=_h(token)).status_code == 404


@pytest.mark.parametrize("change, message", [
    ({"actions": [[0, 0, 0, 0]]}, "actions.0"),
    ({"actions": [[0, 0, 2, 0, 0]]}, "less than or equal to 1"),
    ({"actions": [[0] * 5] * 201}, "actions"),
    ({"actions": []}, "actions"),
    ({"task": "fly"}, "not a task"),
    ({"seed": -1}, "seed"),
    ({"extra": 1}, "extra"),
])
def test_bad_execute_requests_get_422_with_a_message(demo_server, change, message):
    base, token, _, _ = demo_server
    body = {"seed": 0, "actions": [[0.0] * 5], **change}
    r = httpx.post(f"{base}/api/demo/execute", json=body, headers=_h(token))
    assert r.status_code == 422 and message in r.json()["detail"], r.text


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM}")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


@pytest.mark.browser
def test_try_page_plans_executes_and_plays_the_rollout(demo_server, browser, output_dir, tmp_path):
    base, _, lines, links = demo_server
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(links["try"])
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    assert "#token" not in page.url  # the token left the address bar
    page.select_option("#task", "open_drawer")
    page.fill("#seed", "3")
    page.click("#scene-btn")
    page.wait_for_selector("body[data-scene='3:open_drawer']")
    page.click("#examples button:has-text('open drawer')")
    assert page.input_value("#instruction") == "open drawer"
    page.fill("#samples", "12")
    page.fill("#iterations", "2")
    page.click("#plan-btn")
    page.wait_for_selector("body[data-state='executed']", timeout=120_000)
    sizes = page.eval_on_selector_all("#predicted img, #reached img", "els => els.map(e => e.naturalWidth)")
    assert sizes == [64, 64]
    reward = float(page.text_content("#r-reward").split()[0])
    assert 0 <= reward <= 1
    assert "s planning" in page.text_content("#r-time")
    assert "open drawer:" in page.text_content("#r-task")
    # Chromium decodes the WebM: it knows the video's size and length once its data has loaded
    page.wait_for_function("document.querySelector('#rollout').readyState >= 2", timeout=30_000)
    w, dur = page.evaluate("[document.querySelector('#rollout').videoWidth, document.querySelector('#rollout').duration]")
    assert w >= 256 and dur > 2  # 21 frames at 8 per second, enlarged to at least 256 px
    page.screenshot(path=str(output_dir / "try-page.png"), full_page=True)

    # an uploaded photo: planned from, not executed (no simulator state)
    png = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (120, 160, 3), np.uint8)).save(png)
    page.set_input_files("#upload", str(png))
    page.wait_for_selector("body[data-scene='upload']")
    page.fill("#instruction", "turn faucet left")
    page.click("#plan-btn")
    page.wait_for_selector("body[data-state='planned']", timeout=120_000)
    assert page.is_hidden("#reached-fig") and "not executed" in page.text_content("#r-label")
    assert page.eval_on_selector("#predicted img", "e => e.naturalWidth") == 64
    assert errors == []
    page.close()


@pytest.mark.browser
def test_try_page_without_a_token_asks_for_one(demo_server, browser):
    base, token, _, _ = demo_server
    page = browser.new_page()
    page.goto(f"{base}/try")
    page.wait_for_selector("#signin:not(.hidden)")
    page.fill("#signin-token", "lorel_wrong")
    page.click("#signin-form button")
    page.wait_for_selector("#toast")
    assert "token" in page.text_content("#toast")
    page.fill("#signin-token", token)
    page.click("#signin-form button")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.close()
