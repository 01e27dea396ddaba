"""The shipped demo checkpoints: the 16-bit export, its manifest, loading it back into fp32 models, and a real
`lorel serve --demo` process that plans with it on a fresh data dir."""

from __future__ import annotations

import base64
import io
import json

import httpx
import numpy as np
import pytest
import torch
from safetensors import safe_open

from lorel.cli import main
from lorel.demo import DemoModelsError, demo_model_paths, export_demo_models

from .demo_fixtures import demo_models, demo_runs, demo_server, demo_text_cache, start_serve_demo, stop  # noqa: F401
from .conftest import free_port


def _dtypes(folder):
    with safe_open(str(folder / "model.safetensors"), "pt") as f:
        return {f.get_tensor(k).dtype for k in f.keys()}


def test_export_writes_16_bit_weights_and_a_manifest(demo_runs, demo_models):
    reward_run, dyn_run = demo_runs
    manifest = json.loads((demo_models / "manifest.json").read_text())
    assert manifest["dtype"] == "bf16" and "4 reward + 12 dynamics steps" in manifest["command"]
    assert len(manifest["commit"].split("+")[0]) == 40  # the checkout's commit
    for family, run in (("reward", reward_run), ("dynamics", dyn_run)):
        folder = demo_models / family
        assert torch.bfloat16 in _dtypes(folder) and torch.float32 not in _dtypes(folder)
        m = manifest["models"][family]
        size = (folder / "model.safetensors").stat().st_size
        assert m["weights_bytes"] == size and size < 0.55 * m["fp32_tensor_bytes"]
        summary = json.loads((run / "summary.json").read_text())
        assert m["held_out"]["test"] == summary["test"] and m["held_out"]["val"] == summary["best"]["val"]
        cfg = json.loads((folder / "config.json").read_text())
        assert cfg["demo_export"]["command"] == manifest["command"] and cfg["demo_export"]["dtype"] == "bfloat16"
        assert cfg["step"] == json.loads((run / "best" / "config.json").read_text())["step"]
    readme = (demo_models / "README.md").read_text()
    assert f"{manifest['models']['reward']['weights_bytes']:,} bytes" in readme and manifest["command"] in readme
    r = manifest["rounding"]  # measured on a rendered scene: 16 bits move a probability by far less than 0.01
    assert 0 <= r["reward_max_abs_diff"] < 0.01 and 0 <= r["dynamics_frame_max_abs_diff_0_255"] < 2
    assert demo_model_paths(demo_models) == (demo_models / "reward", demo_models / "dynamics")


def test_the_planner_loads_the_16_bit_files_into_fp32_models(demo_runs, demo_models, demo_text_cache):
    from lorel.dynamics import load_dynamics
    from lorel.plan import LearnedDynamics
    from lorel.plan.factory import load_reward_for_planning

    dyn = LearnedDynamics.from_checkpoint(demo_models / "dynamics")
    rew = load_reward_for_planning(demo_models / "reward", cache_dir=demo_text_cache)
    for model in (dyn.model, rew.scorer.model):
        assert {p.dtype for p in model.parameters()} == {torch.float32}
    src = load_dynamics(demo_runs[1]).model.state_dict()
    for k, v in dyn.model.state_dict().items():  # the fp32 weights are the source's, rounded once to bf16
        assert torch.equal(v, src[k].to(torch.bfloat16).to(v.dtype) if v.is_floating_point() else src[k]), k
    assert "/sha:" in dyn.version and "/sha:" in rew.version


def test_export_errors_name_the_problem_and_keep_the_old_folder(demo_runs, demo_models, tmp_path, capsys):
    reward_run, dyn_run = demo_runs
    with pytest.raises(DemoModelsError, match="fp8"):
        export_demo_models(reward_run, dyn_run, tmp_path / "x", command="c", dtype="fp8")
    with pytest.raises(DemoModelsError, match="--command"):
        export_demo_models(reward_run, dyn_run, tmp_path / "x", command=" ")
    before = {p.name: p.read_bytes() for p in demo_models.glob("*.json")}
    # a reward run given as the dynamics model: refused, and the existing demo folder is untouched
    rc = main(["demo-models", "export", "--reward", str(reward_run), "--dynamics", str(reward_run),
               "--out", str(demo_models), "--command", "c", "--no-measure"])
    err = capsys.readouterr().err
    assert rc == 2 and "dynamics" in err and str(reward_run) in err
    assert {p.name: p.read_bytes() for p in demo_models.glob("*.json")} == before
    rc = main(["demo-models", "export", "--reward", str(tmp_path / "nope"), "--dynamics", str(dyn_run),
               "--out", str(tmp_path / "y"), "--command", "c"])
    assert rc == 2 and "nope" in capsys.readouterr().err and not (tmp_path / "y").exists()
    with pytest.raises(DemoModelsError, match="lorel demo-models export"):
        demo_model_paths(tmp_path)


def test_use_demo_models_keeps_configured_checkpoints(demo_models, tmp_path, capsys, monkeypatch):
    from app.demo import use_demo_models
    from app.settings import Settings

    for k in ("LOREL_REWARD_CHECKPOINT", "LOREL_DYNAMICS_CHECKPOINT"):  # use_demo_models sets them: undone after
        monkeypatch.setenv(k, "")
        monkeypatch.delenv(k)
    s = Settings(data_dir=tmp_path, reward_checkpoint=tmp_path / "mine")
    assert use_demo_models(s, demo_models) is s
    s = Settings(data_dir=tmp_path)
    assert use_demo_models(s, tmp_path / "empty") is s and "503" in capsys.readouterr().out
    got = use_demo_models(s, demo_models)
    assert (got.reward_checkpoint, got.dynamics_checkpoint) == (demo_models / "reward", demo_models / "dynamics")
    import os

    assert os.environ["LOREL_DYNAMICS_CHECKPOINT"] == str(demo_models / "dynamics")  # for --workers N processes


def _scene_png() -> str:
    from PIL import Image

    from lorel.envs import LorelTabletopEnv

    env = LorelTabletopEnv()
    obs, _ = env.reset(seed=0)
    env.close()
    buf = io.BytesIO()
    Image.fromarray(obs["image"][0]).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def test_serve_demo_plans_on_a_fresh_data_dir(demo_server):
    """The issue's check: a real `serve --demo` process on a fresh data dir answers POST /api/plan with a plan."""
    base, token, lines, _ = demo_server
    assert any("planning with the demo models" in line for line in lines), "".join(lines)
    body = {"instruction": "open drawer", "images": [_scene_png()], "options": {"samples": 12, "iterations": 2}}
    r = httpx.post(f"{base}/api/plan", json=body, headers={"Authorization": f"Bearer {token}"}, timeout=600)
    assert r.status_code == 200, r.text
    out = r.json()
    assert np.array(out["actions"]).shape == (20, 5) and 0 <= out["predicted_reward"] <= 1
    assert out["models"]["dynamics"].startswith("LatentRecurrentPredictor@step12")
    status = httpx.get(f"{base}/api/plan/status", headers={"Authorization": f"Bearer {token}"}).json()
    assert status["ready"] and status["completed"] >= 1


def test_serve_demo_without_demo_models_still_serves_and_says_how(tmp_path):
    proc, links, lines = start_serve_demo(tmp_path / "data", tmp_path / "no-models", free_port())
    try:
        assert any("lorel demo-models export" in line for line in lines), "".join(lines)
        base = links["try"].split("/try#")[0]
        token = links["try"].split("#token=")[1]
        r = httpx.post(f"{base}/api/plan", json={"instruction": "x", "images": ["AA=="]},
                       headers={"Authorization": f"Bearer {token}"}, timeout=60)
        assert r.status_code == 503 and "no dynamics model configured" in r.json()["detail"]
    finally:
        stop(proc)
