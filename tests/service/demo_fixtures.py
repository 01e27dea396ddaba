"""Fixtures of the demo tests: tiny real reward and dynamics runs, their 16-bit demo export, and a real
`lorel serve --demo` process that plans with it. Imported by tests/service/test_demo*.py and test_try*.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from .conftest import free_port
from .test_cli import _start_demo, _wait_serving
from .test_cli import _stop as stop  # noqa: F401 - the demo tests stop their servers with it


@pytest.fixture(scope="session")
def demo_text_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("demo-text-cache")


@pytest.fixture(scope="session")
def demo_runs(sim_snapshot_path, demo_text_cache, tmp_path_factory) -> tuple[Path, Path]:
    """(reward run, dynamics run): a few steps each through the families' own trainers (plumbing, not quality)."""
    import torch

    from lorel.dynamics.train import TrainConfig as DynConfig, train as train_dyn
    from lorel.reward.train import TrainConfig as RewConfig, train as train_rew

    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("demo-runs")
    train_dyn(DynConfig(snapshot=str(sim_snapshot_path), out=str(base / "dynamics"), preset="tiny", steps=12,
                        batch_size=4, decode_steps=2, val_fraction=0.1, val_episodes=4, eval_every=12, log_every=6,
                        ckpt_every=12, warmup=2, device="cpu", threads=1, progress=False))
    train_rew(RewConfig(snapshot=str(sim_snapshot_path), out=str(base / "reward"), steps=4, n_pos=4, eval_every=2,
                        eval_rows=16, threads=1, device="cpu", cache_dir=str(demo_text_cache), progress=False,
                        test_fraction=0.25))
    return base / "reward", base / "dynamics"


@pytest.fixture(scope="session")
def demo_models(demo_runs, demo_text_cache, tmp_path_factory) -> Path:
    """The runs exported as `lorel demo-models export` does it (bf16), into a folder like models/demo/."""
    from lorel.demo import export_demo_models

    out = tmp_path_factory.mktemp("demo-export") / "demo"
    export_demo_models(*demo_runs, out, command="tests/service/demo_fixtures.py: 4 reward + 12 dynamics steps",
                       cache_dir=demo_text_cache)
    return out


def start_serve_demo(data_dir: Path, models: Path | None, port: int, *, episodes: int = 2):
    """`lorel serve --demo` as a user starts it (test_cli's helper), on a fresh data dir, planning with
    ``models``; returns (process, links, printed lines) once it answers."""
    args = ["--demo-models", str(models)] if models is not None else []
    lines: list[str] = []
    proc, links = _start_demo(data_dir.parent, port, *args, episodes=episodes, lines=lines,
                              env={"LOREL_PLAN_THREADS": "1"})
    _wait_serving(f"http://127.0.0.1:{port}", proc)
    return proc, links, lines


@pytest.fixture(scope="session")
def demo_server(demo_models, tmp_path_factory):
    """(base URL, the try link's token, printed lines, links) of one `serve --demo` process planning with the
    exported models."""
    data = tmp_path_factory.mktemp("demo-serve") / "data"  # its own folder: _start_demo runs in data's parent
    port = free_port()
    proc, links, lines = start_serve_demo(data, demo_models, port)
    try:
        yield f"http://127.0.0.1:{port}", links["try"].split("#token=")[1], lines, links
    finally:
        stop(proc)
