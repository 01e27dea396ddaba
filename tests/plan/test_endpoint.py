"""POST /api/plan through the real app (FastAPI TestClient, no browser): plans, 401/403s, 422s, 429s, 503s."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image


def _app(tmp_path, **settings):
    from app.main import create_app
    from app.settings import Settings

    return create_app(Settings(data_dir=tmp_path, migrate_on_start=True, **settings))


def _token(app, name="robot", role="planner") -> dict:
    from app.users import add_user

    with app.state.store.writing() as s:
        _, token = add_user(s, name, role)
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def client(plan_dynamics_ckpt, plan_reward_run, plan_text_cache, tmp_path_factory):
    app = _app(tmp_path_factory.mktemp("svc"), dynamics_checkpoint=plan_dynamics_ckpt,
               reward_checkpoint=plan_reward_run)
    with TestClient(app, headers=_token(app)) as c:  # runs the lifespan: models load here, once
        pm = app.state.plan_service.models()
        assert pm.ready, pm.problems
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
    ({"hand": [0.0, 0.5]}, "hand"),
    ({"hand": [0.0, "x", 0.1]}, "hand"),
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


def test_a_hand_walk_model_starts_its_walk_at_the_hand_the_robot_sends(plan_reward_run, sim_snapshot_path,
                                                                        start_view, png_b64, tmp_path):
    """A robot that knows its hand's position sends it (JSON or a multipart field); a hand-walk model plans from
    there; a model without the walk ignores it (the module's client, below)."""
    from lorel.dynamics.train import TrainConfig, train

    walk = tmp_path / "walk"
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(walk), preset="tiny", model={"hand_walk": True},
                      steps=40, lr=3e-3, batch_size=4, decode_steps=2, val_fraction=0.1, val_episodes=4,
                      eval_every=40, log_every=10, ckpt_every=40, warmup=2, device="cpu", threads=1, progress=False))
    # 40 steps: enough for the start to show in the predicted frame's pixels (at 12 it moved them by 1e-5)
    app = _app(tmp_path / "svc", dynamics_checkpoint=str(walk), reward_checkpoint=plan_reward_run,
               plan_precision="fp32")
    img = start_view[0][0]
    body = {"instruction": "open drawer", "images": [png_b64(img)], "options": {**SMALL, "seed": 1}}
    with TestClient(app, headers=_token(app)) as c:
        plans = [c.post("/api/plan", json={**body, **extra}) for extra in
                 ({}, {"hand": [0.0, 0.45, 0.1]}, {"hand": [0.25, 0.75, 0.02]})]
        assert all(r.status_code == 200 for r in plans), [r.text for r in plans]
        finals = [r.json()["predicted_final_images"][0] for r in plans]
        assert len(set(finals)) == 3  # the estimate's start and two measured ones: three predicted frames
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        form = c.post("/api/plan", files=[("images", ("front.png", buf.getvalue(), "image/png"))],
                      data={"instruction": "open drawer", "options": json.dumps({**SMALL, "seed": 1}),
                            "hand": json.dumps([0.0, 0.45, 0.1])})
        assert form.status_code == 200 and form.json()["predicted_final_images"][0] == finals[1]


def test_a_model_without_the_walk_ignores_the_hand(client, start_view, png_b64):
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])], "options": {**SMALL, "seed": 2}}
    plain, handed = client.post("/api/plan", json=body), client.post("/api/plan", json={**body, "hand": [0, 0.5, 0]})
    assert plain.status_code == handed.status_code == 200
    assert plain.json()["actions"] == handed.json()["actions"]
    # Python's JSON (and so starlette's) reads NaN and Infinity; a hand of them is refused by name
    bad = client.post("/api/plan", content=json.dumps({**body, "hand": [0.0, float("nan"), 0.1]}),
                      headers={"content-type": "application/json"})
    assert bad.status_code == 422 and "3 finite numbers" in bad.json()["detail"]


def test_non_json_body_is_422(client):
    r = client.post("/api/plan", content=b"instruction=open", headers={"content-type": "text/plain"})
    assert r.status_code == 422 and "not JSON" in r.json()["detail"]


def _gif(img):
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="GIF")
    return base64.b64encode(buf.getvalue()).decode()


def test_no_models_means_503_naming_the_training_commands(tmp_path, start_view, png_b64):
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])]}
    app = _app(tmp_path / "a")
    with TestClient(app, headers=_token(app)) as c:
        r = c.post("/api/plan", json=body)
    assert r.status_code == 503
    d = r.json()["detail"]
    assert "lorel dynamics train" in d and "lorel reward train" in d and "LOREL_DYNAMICS_CHECKPOINT" in d


def test_broken_checkpoint_is_503_not_a_crash(tmp_path, plan_reward_run, start_view, png_b64):
    (tmp_path / "empty").mkdir()
    app = _app(tmp_path / "b", dynamics_checkpoint=tmp_path / "empty", reward_checkpoint=plan_reward_run)
    c = TestClient(app, headers=_token(app))  # no lifespan run: models load on the first request instead
    r = c.post("/api/plan", json={"instruction": "open drawer", "images": [png_b64(start_view[0][0])]})
    assert r.status_code == 503
    assert "could not be loaded" in r.json()["detail"] and "lorel dynamics train" in r.json()["detail"]
    assert "reward" not in r.json()["detail"].split(";")[0]


def test_openapi_lists_the_plan_route(client):
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/api/plan"]["post"]["requestBody"]["content"]
    assert "application/json" in body and "multipart/form-data" in body


# -- issue 12, item 1: who may plan, and what a plan request may cost the service --------------------------
def test_plan_callers_need_a_planner_or_admin_token(client, start_view, png_b64):
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])], "options": SMALL}
    r = client.post("/api/plan", json=body, headers={"Authorization": ""})
    assert r.status_code == 401
    assert client.post("/api/plan", json=body, headers={"Authorization": "Bearer nope"}).status_code == 401
    r = client.post("/api/plan", json=body, headers=_token(client.app, "annotator-a", "annotator"))
    assert r.status_code == 403 and "planner" in r.json()["detail"]
    assert client.post("/api/plan", json=body, headers=_token(client.app, "boss", "admin")).status_code == 200
    assert client.get("/api/plan/status", headers={"Authorization": ""}).status_code == 401


def test_readiness_is_checked_before_the_body_is_read(tmp_path):
    app = _app(tmp_path / "r")
    with TestClient(app, headers=_token(app)) as c:
        r = c.post("/api/plan", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 503 and "lorel dynamics train" in r.json()["detail"]


def test_a_full_plan_queue_answers_429_with_retry_after_before_reading_the_body(client, start_view, png_b64):
    svc = client.app.state.plan_service
    taken = 0
    try:
        while True:  # hold every slot, as waiting plans would
            try:
                svc.admit()
            except Exception:
                break
            taken += 1
        assert taken == svc.capacity
        r = client.post("/api/plan", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 429, r.text
        assert int(r.headers["Retry-After"]) >= 1 and "busy" in r.json()["detail"]
    finally:
        for _ in range(taken):
            svc.release()
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])], "options": SMALL}
    assert client.post("/api/plan", json=body).status_code == 200
    assert svc.status()["in_use"] == 0 and svc.status()["refused"] >= 1


def test_a_huge_image_is_refused_from_its_header_without_decoding(client, monkeypatch):
    from PIL import Image, ImageFile

    buf = io.BytesIO()
    Image.new("1", (9000, 9000)).save(buf, format="PNG")  # a small file that claims 81 megapixels
    decoded = []
    real_load = ImageFile.ImageFile.load
    monkeypatch.setattr(ImageFile.ImageFile, "load", lambda self: decoded.append(self.size) or real_load(self))
    body = {"instruction": "open drawer", "images": [base64.b64encode(buf.getvalue()).decode()], "options": SMALL}
    r = client.post("/api/plan", json=body)
    assert r.status_code == 422 and "9000x9000" in r.json()["detail"]
    assert decoded == []


def test_planner_options_are_bounded_by_the_settings(client, start_view, png_b64):
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])]}
    s = client.app.state.settings
    for name, value in (("samples", s.plan_max_samples + 1), ("iterations", s.plan_max_iterations + 1),
                        ("horizon", s.plan_max_horizon + 1)):
        r = client.post("/api/plan", json={**body, "options": {name: value}})
        assert r.status_code == 422, r.text
        assert f"LOREL_PLAN_MAX_{name.upper()}" in r.json()["detail"]


def test_plans_run_in_the_planner_process_and_a_cancelled_job_is_skipped(client, start_view):
    import os

    from app.plan_service import PlanCancelled, PlanJob
    from lorel.plan import PRESETS

    svc = client.app.state.plan_service
    img = start_view[0]
    cfg = PRESETS["sim"].with_options(**SMALL)
    svc.admit()
    assert svc.submit(PlanJob("open drawer", img, img, cfg, 0)).result(120).actions.shape == (20, 5)
    pid = svc.status()["planner_pid"]
    assert pid and pid != os.getpid()  # not the server's threads: its own process
    job = PlanJob("open drawer", img, img, cfg, 0)
    job.cancel()  # the client went away while the job waited
    before = svc.stats.cancelled
    svc.admit()
    with pytest.raises(PlanCancelled):
        svc.submit(job).result(120)
    assert svc.stats.cancelled == before + 1 and svc.status()["in_use"] == 0


def test_a_planner_process_that_dies_fails_its_plan_and_the_next_plan_gets_a_new_one(client, start_view, png_b64):
    import os
    import signal

    svc = client.app.state.plan_service
    body = {"instruction": "open drawer", "images": [png_b64(start_view[0][0])], "options": SMALL}
    assert client.post("/api/plan", json=body).status_code == 200
    old = svc.status()["planner_pid"]
    os.kill(old, signal.SIGKILL)
    r = client.post("/api/plan", json=body)
    if r.status_code == 500:  # the dispatcher saw the death while sending: this plan fails, with the reason
        assert "planner process" in r.json()["detail"]
        r = client.post("/api/plan", json=body)
    assert r.status_code == 200, r.text
    assert svc.status()["planner_pid"] not in (None, old)


def test_a_running_plan_stops_at_the_next_iteration_once_cancelled():
    import torch

    from app.plan_service import Cancellable, PlanCancelled
    from lorel.plan import CallableCost, CEMConfig, Observation, Planner, Rollout

    calls = []

    def score(s0, frames):
        calls.append(1)  # the disconnect arrives during the first iteration
        return frames.flatten(1).mean(1)

    class Still:  # a rollout model that returns a blank frame: enough to drive CEM
        name, version, views, image_size, action_dim = "still", "0", 1, 8, 5

        def bind(self, obs, need_frames=True, need_states=False):
            return lambda a: Rollout(frames=torch.zeros(a.shape[0], 1, 3, 8, 8))

    cost = Cancellable(CallableCost(score), lambda: bool(calls))
    planner = Planner(Still(), cost, CEMConfig(samples=4, iterations=5))
    with pytest.raises(PlanCancelled):
        planner.plan(Observation(np.zeros((1, 8, 8, 3), np.uint8)), with_frame=False)
    assert len(calls) == 1


def test_the_service_precision_setting_reaches_the_planner_process(client, plan_dynamics_ckpt, plan_reward_run,
                                                                   plan_scorer, start_view, png_b64, tmp_path):
    """LOREL_PLAN_PRECISION: the default service plans in "auto" (resolved and reported in options); one set
    to fp32 answers with the library's fp32 plan's score (the actions are not compared: the tiny reward is flat to
    1e-7, so another thread count in the planner process may order the candidates differently)."""
    from pydantic import ValidationError

    from app.settings import Settings
    from lorel.core.precision import resolve_precision
    from lorel.plan import CEMConfig, LearnedDynamics, LorelRewardCost, Observation, Planner

    img = start_view[0]
    body = {"instruction": "open drawer", "images": [png_b64(img[0])], "options": {**SMALL, "seed": 2}}
    assert client.post("/api/plan", json=body).json()["options"]["precision"] == resolve_precision("auto", "cpu")
    app = _app(tmp_path, dynamics_checkpoint=plan_dynamics_ckpt, reward_checkpoint=plan_reward_run,
               plan_precision="fp32")
    with TestClient(app, headers=_token(app)) as c:
        out = c.post("/api/plan", json=body).json()
    assert out["options"]["precision"] == "fp32"
    lib = Planner(LearnedDynamics.from_checkpoint(plan_dynamics_ckpt), LorelRewardCost(plan_scorer, "open drawer"),
                  CEMConfig(**SMALL, precision="fp32")).plan(Observation(img), seed=2)
    assert out["predicted_reward"] == pytest.approx(lib.score, abs=1e-5)
    with pytest.raises(ValidationError):
        Settings(data_dir=tmp_path, plan_precision="fp16")


def test_a_compiled_service_planner_warms_up_and_plans_as_the_eager_one(client, plan_dynamics_ckpt, plan_reward_run,
                                                                        plan_scorer, start_view, png_b64, tmp_path):
    """LOREL_PLAN_COMPILE: the planner process compiles both networks and plans once at start, so the first
    request of the default shape finds them compiled; the answer says so and matches the eager fp32 plan's score
    (fusion reorders float sums, so not to the bit)."""
    from lorel.core.loop import compiler_found
    from lorel.plan import PRESETS, LearnedDynamics, LorelRewardCost, Observation, Planner

    if not compiler_found():
        pytest.skip("torch.compile's CPU backend needs a C++ compiler on PATH")
    img = start_view[0]
    body = {"instruction": "open drawer", "images": [png_b64(img[0])], "options": {"seed": 3}}
    eager = client.post("/api/plan", json=body).json()
    assert eager["options"]["compiled"] is False
    app = _app(tmp_path, dynamics_checkpoint=plan_dynamics_ckpt, reward_checkpoint=plan_reward_run,
               plan_precision="fp32", plan_compile=True)
    with TestClient(app, headers=_token(app)) as c:
        out = c.post("/api/plan", json=body).json()
    assert out["options"]["compiled"] is True and out["options"]["precision"] == "fp32"
    cfg = PRESETS["sim"].with_options(precision="fp32")
    lib = Planner(LearnedDynamics.from_checkpoint(plan_dynamics_ckpt), LorelRewardCost(plan_scorer, "open drawer"),
                  cfg).plan(Observation(img), seed=3)
    assert out["predicted_reward"] == pytest.approx(lib.score, abs=1e-4)
    assert len(out["actions"]) == cfg.horizon
