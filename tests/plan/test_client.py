"""The closed-loop client against a real uvicorn on loopback: simulator <-> HTTP <-> planner."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(plan_dynamics_ckpt, plan_reward_run, plan_text_cache, tmp_path_factory):
    data = tmp_path_factory.mktemp("uvicorn")
    port = _free_port()
    env = dict(os.environ, LOREL_DATA_DIR=str(data), LOREL_MIGRATE_ON_START="true", OMP_NUM_THREADS="1",
               LOREL_DYNAMICS_CHECKPOINT=str(plan_dynamics_ckpt), LOREL_REWARD_CHECKPOINT=str(plan_reward_run),
               LOREL_CACHE_DIR=str(plan_text_cache),
               # room for one plan long enough to queue another behind it, however fast planning gets
               LOREL_PLAN_MAX_SAMPLES="2000", LOREL_PLAN_MAX_ITERATIONS="10")
    log = open(data / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host",
                             "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 180
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"uvicorn exited: {(data / 'server.log').read_text()[-2000:]}")
            try:
                if httpx.get(f"{url}/openapi.json", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.time() > deadline:
                raise RuntimeError("uvicorn did not start in 180 s")
            time.sleep(0.5)
        made = subprocess.run([sys.executable, "-m", "lorel", "users", "add", "robot-1", "--role", "planner"],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert made.returncode == 0, made.stderr
        token = [x for x in made.stdout.splitlines() if x.startswith("token: ")][0].split(" ", 1)[1]
        yield url, token
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def test_closed_loop_client_runs_an_episode_over_http(server):
    url, token = server
    cmd = [sys.executable, str(ROOT / "scripts" / "plan_client.py"), "--url", url, "--token", token,
           "--task", "open_drawer",
           "--preset", "robot", "--samples", "8", "--iterations", "2", "--episode-steps", "10", "--seed", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    ep, summary = lines[0], lines[-1]
    assert ep["task"] == "open_drawer" and 1 <= ep["steps"] <= 10
    # robot preset: 5 actions per plan, so 10 steps take 2 plans unless the task succeeded in the first 5
    assert ep["plans"] == (1 if ep["success"] and ep["success_step"] <= 5 else 2)
    assert ep["models"]["dynamics"].startswith("LatentRecurrentPredictor")
    assert all(c["round_trip_s"] > 0 for c in ep["plan_calls"])
    assert summary["episodes"] == 1


def test_client_reports_service_errors(server):
    url, token = server
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "plan_client.py"), "--url", url + "/nope",
                           "--episode-steps", "1"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode != 0
    assert "404" in proc.stderr
    # without a planner token the service refuses, and the client says so
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "plan_client.py"), "--url", url, "--token", "",
                           "--episode-steps", "1"], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={k: v for k, v in os.environ.items() if k != "LOREL_TOKEN"})
    assert proc.returncode != 0 and "401" in proc.stderr


def _body(start_view, png_b64, **options):
    return {"instruction": "open drawer", "images": [png_b64(start_view[0][0])], "options": options}


def test_a_plan_whose_client_went_away_is_dropped(server, start_view, png_b64):
    """One long plan occupies the planner; a second request is queued and its client hangs up: the
    queued plan is never run (the status counts it cancelled), and the first still completes."""
    import threading

    url, token = server
    auth = {"Authorization": f"Bearer {token}"}
    before = httpx.get(f"{url}/api/plan/status", headers=auth, timeout=10).json()
    long = {}

    def first():
        # 10x the work of 400 x 5, with which the bf16 planner finished inside the second client's 1 s wait
        body = _body(start_view, png_b64, samples=2000, iterations=10, horizon=30)  # the most a request may ask
        # a generous timeout: on a loaded 2-core machine this plan took over 300 s (a CI run beside evaluations)
        long["r"] = httpx.post(f"{url}/api/plan", json=body, headers=auth, timeout=900)

    t = threading.Thread(target=first)
    t.start()
    deadline = time.time() + 60
    while httpx.get(f"{url}/api/plan/status", headers=auth, timeout=10).json()["in_use"] < 1:
        assert time.time() < deadline
        time.sleep(0.05)
    with pytest.raises(httpx.TimeoutException):
        httpx.post(f"{url}/api/plan", json=_body(start_view, png_b64, samples=8, iterations=1), headers=auth,
                   timeout=httpx.Timeout(10, read=1.0))
    t.join(900)
    assert "r" in long, "the long plan did not answer within 900 s"
    assert long["r"].status_code == 200, long["r"].text
    deadline = time.time() + 30
    while True:
        st = httpx.get(f"{url}/api/plan/status", headers=auth, timeout=10).json()
        if st["cancelled"] > before["cancelled"] or time.time() > deadline:
            break
        time.sleep(0.2)
    assert st["cancelled"] == before["cancelled"] + 1, st
    assert st["completed"] == before["completed"] + 1 and st["in_use"] == 0, st
