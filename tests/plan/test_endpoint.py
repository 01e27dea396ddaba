"""POST /api/plan through the real app (FastAPI TestClient, no browser): plans, 422s, 503s."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image


def _app(tmp_path, **models):
    from app.main import create_app
    from app.settings import Settings

    return create_app(Settings(data_dir=tmp_path, migrate_on_start=True, **models))


@pytest.fixture(scope="module")
def client(plan_dynamics_ckpt, plan_reward_run, plan_text_cache, tmp_path_factory):
    app = _app(tmp_path_factory.mktemp("svc"), dynamics_checkpoint=plan_dynamics_ckpt,
               reward_checkpoint=plan_reward_run)
    with TestClient(app) as c:  # runs the lifespan: models load here, once
        assert app.state.plan_models.ready, app.state.plan_models.problems
        yield c


SMALL = {"samples": 12, "iterations": 2}


def test_plan_from_json_base64(client, start_view, png_b64):
    img = start_view[0]
    body = {"instruction": "open drawer", "images": [png_b64(img[0])], "options": {**SMALL, "seed": 3}}
    r = client.post("/api/plan", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    acts = np.array(out["actions"])
    assert acts.shape == (20, 5) and np.abs(acts).max() <= 1
    assert 0 <= out["predicted_reward"] <= 1
    final = Image.open(io.BytesIO(base64.b64decode(out["predicted_final_images"][0])))
    assert final.format == "PNG" and final.size == (64, 64)
    assert out["models"]["dynamics"].startswith("LatentRecurrentPredictor@step12")
    assert out["models"]["reward"].startswith("RewardClassifier@step")
    assert set(out["timing"]) >= {"decode_s", "plan_s", "total_s"}
    assert out["options"]["samples"] == 12 and out["options"]["seed"] == 3
    # deterministic given the seed; the data: URL form is accepted too
    body["images"] = ["data:image/png;base64," + body["images"][0]]
    assert client.post("/api/plan", json=body).json()["actions"] == out["actions"]


def test_plan_from_multipart_matches_json(client, start_view, png_b64):
    img = start_view[0][0]
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    files = [("images", ("front.png", buf.getvalue(), "image/png")),
             ("initial_images", ("first.png", buf.getvalue(), "image/png"))]
    data = {"instruction": "open drawer", "options": json.dumps({**SMALL, "seed": 4})}
    r = client.post("/api/plan", files=files, data=data)
    assert r.status_code == 200, r.text
    j = client.post("/api/plan", json={"instruction": "open drawer", "images": [png_b64(img)],
                                       "initial_images": [png_b64(img)], "options": {**SMALL, "seed": 4}})
    assert r.json()["actions"] == j.json()["actions"]


def test_robot_preset_and_jpeg(client, start_view, png_b64):
    img = start_view[0][0]
    r = client.post("/api/plan", json={"instruction": "close drawer", "images": [png_b64(img, "JPEG")],
                                       "options": {"preset": "robot", "samples": 8}})
    assert r.status_code == 200, r.text
    assert np.array(r.json()["actions"]).shape == (5, 5)
    assert r.json()["options"]["samples"] == 8 and r.json()["options"]["replan_every"] == 5


@pytest.mark.parametrize("change, message", [
    ({"instruction": "   "}, "instruction"),
    ({"instruction": ""}, "instruction"),
    ({"images": ["small"]}, "32x32"),
    ({"images": ["twice"]}, "2 image(s)"),
    ({"images": ["not base64!"]}, "not valid base64"),
    ({"images": ["gif"]}, "GIF"),
    ({"images": []}, "images"),
    ({"options": {"samples": 1}}, "samples"),
    ({"options": {"temperature": 2}}, "temperature"),
    ({"initial_images": ["small"]}, "initial_images[0]"),
])
def test_bad_requests_get_422_with_a_message(client, start_view, png_b64, change, message):
    img = start_view[0][0]
    special = {"small": [png_b64(img[::2, ::2].copy())], "twice": [png_b64(img), png_b64(img)],
               "gif": [_gif(img)]}
    body = {"instruction": "open drawer", "images": [png_b64(img)], "options": SMALL}
    for k, v in change.items():
        body[k] = special[v[0]] if isinstance(v, list) and v and v[0] in special else v
    r = client.post("/api/plan", json=body)
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"]


def test_non_json_body_is_422(client):
    r = client.post("/api/plan", content=b"instruction=open", headers={"content-type": "text/plain"})
    assert r.status_code == 422 and "not JSON" in r.json()["detail"]


def _gif(img):
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="GIF")
    return base64.b64encode(buf.getvalue()).decode()


def test_no_models_means_503_naming_the_training_commands(tmp_path, start_view, png_b64):
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])]}
    with TestClient(_app(tmp_path / "a")) as c:
        r = c.post("/api/plan", json=body)
    assert r.status_code == 503
    d = r.json()["detail"]
    assert "lorel dynamics train" in d and "lorel reward train" in d and "LOREL_DYNAMICS_CHECKPOINT" in d


def test_broken_checkpoint_is_503_not_a_crash(tmp_path, plan_reward_run, start_view, png_b64):
    (tmp_path / "empty").mkdir()
    app = _app(tmp_path / "b", dynamics_checkpoint=tmp_path / "empty", reward_checkpoint=plan_reward_run)
    c = TestClient(app)  # no lifespan run: models load on the first request instead
    r = c.post("/api/plan", json={"instruction": "open drawer", "images": [png_b64(start_view[0][0])]})
    assert r.status_code == 503
    assert "could not be loaded" in r.json()["detail"] and "lorel dynamics train" in r.json()["detail"]
    assert "reward" not in r.json()["detail"].split(";")[0]


def test_openapi_lists_the_plan_route(client):
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/api/plan"]["post"]["requestBody"]["content"]
    assert "application/json" in body and "multipart/form-data" in body
