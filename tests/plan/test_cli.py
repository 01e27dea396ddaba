"""`lorel plan tasks` and `lorel plan image` end to end, and their user errors."""

from __future__ import annotations

import json

from PIL import Image

from lorel.cli import main


def test_plan_tasks_with_the_simulator_and_oracle_writes_figures(tmp_path, capsys):
    out = tmp_path / "tasks"
    rc = main(["plan", "tasks", "--model", "sim", "--cost", "oracle", "--tasks", "turn_faucet_right", "--trials", "1",
               "--samples", "20", "--iterations", "2", "--no-progress", "--out", str(out)])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["tasks"] == {"turn_faucet_right": "1/1"}
    res = json.loads((out / "result.json").read_text())
    assert res["tasks"]["turn_faucet_right"]["episodes"][0]["success"] is True
    assert res["config"]["samples"] == 20
    for name in ("table.md", "success.png", "episodes.png"):
        assert (out / name).stat().st_size > 0


def test_plan_image_from_files(plan_dynamics_ckpt, plan_reward_run, start_view, tmp_path, capsys):
    png = tmp_path / "front.png"
    Image.fromarray(start_view[0][0]).save(png)
    rc = main(["plan", "image", "--dynamics", str(plan_dynamics_ckpt), "--reward", str(plan_reward_run),
               "--instruction", "open drawer", "--image", str(png), "--samples", "8", "--iterations", "1",
               "--out", str(tmp_path / "o")])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert len(printed["actions"]) == 20 and 0 <= printed["predicted_reward"] <= 1
    assert Image.open(tmp_path / "o" / "predicted_final_view0.png").size == (64, 64)


def test_plan_cli_user_errors(plan_dynamics_ckpt, capsys):
    assert main(["plan", "tasks", "--model", str(plan_dynamics_ckpt), "--cost", "oracle"]) == 2
    assert "oracle cost reads simulator states" in capsys.readouterr().err
    assert main(["plan", "tasks", "--model", "sim", "--cost", "reward"]) == 2
    assert "needs --reward" in capsys.readouterr().err
    assert main(["plan", "tasks", "--model", "sim", "--cost", "oracle", "--samples", "1"]) == 2
    assert "samples must be" in capsys.readouterr().err
    assert main(["plan", "tasks", "--model", "sim", "--cost", "oracle", "--tasks", "fly"]) == 2
    assert "unknown task" in capsys.readouterr().err
