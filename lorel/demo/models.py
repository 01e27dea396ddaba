"""The demo checkpoints: a reward and a dynamics model in 16 bits, small enough to ship in the repository.

Why a folder of the repository (models/demo/) and not package data: the project runs from a clone with an
editable install (scripts/setup.sh), like web/; the weights stay out of any wheel, and the lead can replace them
with a plain commit. Each model is a flat checkpoint folder (config.json + model.safetensors) that every loader
already reads (lorel.core.checkpoint.find_checkpoint), so nothing downstream knows they are a demo.

Why 16-bit files and fp32 models: halving the bytes is what makes the reward model a few MB; torch's
load_state_dict copies bf16/fp16 tensors into the fp32 parameters of the model it builds, so the planner runs
the fp32 model it always ran (a precision choice at run time stays the planner's). bf16 is the default: it
keeps fp32's exponent range, so no weight overflows or flushes to zero; fp16 keeps three more mantissa bits.
The export measures what the rounding changes in each model's output on a rendered scene (manifest.json).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
from pathlib import Path

import numpy as np
import torch

from ..core.atomic import atomic_dir
from ..core.checkpoint import CONFIG, FORMAT, WEIGHTS, CheckpointError, find_checkpoint, read_config, read_weights, \
    save_safetensors

REPO_ROOT = Path(__file__).resolve().parents[2]
DEMO_MODELS_DIR = REPO_ROOT / "models" / "demo"
DEMO_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
MANIFEST = "manifest.json"
FAMILIES = ("reward", "dynamics")  # the sub-folder of each model is its family's name
EXPORT_COMMAND = "lorel demo-models export --reward RUN --dynamics RUN --out models/demo --command '...'"


class DemoModelsError(ValueError):
    """Demo checkpoints that cannot be written or used (the message names the folder)."""


def demo_model_paths(folder: str | os.PathLike | None = None) -> tuple[Path, Path]:
    """(reward, dynamics) checkpoint folders under ``folder`` (default models/demo/), or DemoModelsError
    saying what is missing and which command writes it."""
    folder = Path(folder) if folder is not None else DEMO_MODELS_DIR
    paths = []
    for family in FAMILIES:
        sub = folder / family
        missing = [n for n in (CONFIG, WEIGHTS) if not (sub / n).is_file()]
        if missing:
            raise DemoModelsError(f"{sub}: no demo {family} model ({', '.join(missing)} missing); write the demo "
                                  f"models with `{EXPORT_COMMAND}`")
        paths.append(sub)
    return paths[0], paths[1]


def git_commit(repo: Path = REPO_ROOT) -> str:
    """The checkout's commit, with '+dirty' when tracked files differ from it; '' outside a git checkout."""
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return sha + ("+dirty" if dirty else "")


def _run_folder(ckpt: Path) -> Path | None:
    return ckpt.parent if ckpt.name in ("best", "last") else None


def _held_out(ckpt: Path) -> dict:
    """The run's own held-out figures (summary.json: test split, and the validation of the picked step)."""
    run = _run_folder(ckpt)
    summary = run / "summary.json" if run is not None else None
    if summary is None or not summary.is_file():
        return {}
    try:
        s = json.loads(summary.read_text())
    except (OSError, ValueError) as exc:
        raise DemoModelsError(f"{summary}: unreadable ({exc})") from exc
    out = {k: s[k] for k in ("test", "test_step") if k in s}
    if isinstance(s.get("best"), dict):
        out["val"] = s["best"].get("val")
        out["selected_by"] = s["best"].get("metric")
    return out


def _convert(src: str | os.PathLike, family: str, dtype: torch.dtype, dst: Path, export: dict) -> dict:
    """One checkpoint -> ``dst`` (config.json + 16-bit model.safetensors); returns its manifest entry."""
    try:
        folder = find_checkpoint(src)
        config = read_config(folder, family)
        state = read_weights(folder, config)
    except CheckpointError as exc:
        raise DemoModelsError(f"{family}: {exc}") from exc
    # Integer buffers (BatchNorm's step counts) stay as they are; only floating weights are rounded.
    small = {k: (v.to(dtype) if v.is_floating_point() else v).contiguous() for k, v in state.items()}
    config = {k: v for k, v in config.items() if k != "migrated_from"}  # keys are mapped now: current format
    config["format"] = FORMAT
    config["demo_export"] = {**export, "source": str(Path(folder).resolve()), "dtype": str(dtype).split(".")[-1]}
    dst.mkdir(parents=True)
    save_safetensors(small, dst / WEIGHTS, {"format": FORMAT, "family": family, "step": str(config["step"])})
    (dst / CONFIG).write_text(json.dumps(config, indent=2, default=str))
    os.chmod(dst / WEIGHTS, 0o644)  # shipped files: readable by the service's user, like config.json
    src_bytes = sum(v.numel() * v.element_size() for v in state.values())
    return {"model_class": config.get("model_class"), "step": config.get("step"),
            "snapshot": config.get("snapshot"), "cameras": config.get("cameras"),
            "image_size": (config.get("model") or {}).get("image_size"),
            "source": str(Path(folder).resolve()), "weights_bytes": (dst / WEIGHTS).stat().st_size,
            "fp32_tensor_bytes": src_bytes,
            "sha256": hashlib.sha256((dst / WEIGHTS).read_bytes()).hexdigest(), "held_out": _held_out(folder)}


def _scene(views: int, size: int, cameras, seed: int = 0, steps: int = 10):
    """A rendered start frame and the frames of a short random rollout from the simulator (real inputs)."""
    from ..envs import LorelTabletopEnv

    env = LorelTabletopEnv(image_size=size, cameras=tuple(cameras), max_episode_steps=10**9)
    try:
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        frames = [obs["image"]]
        for _ in range(steps):
            obs, *_ = env.step(rng.uniform(-1, 1, 5).astype(np.float32))
            frames.append(obs["image"])
    finally:
        env.close()
    frames = np.stack(frames)
    assert frames.shape[1] == views, (frames.shape, views)
    return frames


def measure_rounding(src_reward, src_dynamics, out: Path, cache_dir=None, seed: int = 0) -> dict:
    """What 16 bits change: the reward's probabilities and the dynamics model's predicted frame, from the fp32
    source models and from the exported ones, on the same rendered scene, task instructions and actions."""
    from ..dynamics import load_dynamics
    from ..envs import TASKS
    from ..reward import load_reward

    r32, r16 = (load_reward(p, cache_dir=cache_dir) for p in (src_reward, out / "reward"))
    d32, d16 = (load_dynamics(p) for p in (src_dynamics, out / "dynamics"))
    cfg = d32.config
    cameras = cfg.get("cameras") or ["lorel_front"]
    frames = _scene(len(cameras), int(cfg["model"]["image_size"]), cameras, seed)
    texts = [t.instruction for t in TASKS.values()]
    n = len(frames) - 1
    s0 = np.repeat(frames[:1], n * len(texts), axis=0)
    s = np.tile(frames[1:], (len(texts), 1, 1, 1, 1))
    with torch.no_grad():
        emb = r32.encode(texts).repeat_interleave(n, dim=0)
        p32, p16 = r32.score(s0, s, emb), r16.score(s0, s, emb)
        x = torch.from_numpy(frames[:1]).permute(0, 1, 4, 2, 3).float() / 255.0
        acts = torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, (8, 20, 5)).astype(np.float32))
        f32 = d32.model.predict_final(d32.model.encode(x), acts)
        f16 = d16.model.predict_final(d16.model.encode(x), acts)
    return {"scene": f"LorelTabletopEnv reset seed {seed}, {n} random actions; the six task instructions",
            "reward_max_abs_diff": round(float((p32 - p16).abs().max()), 6),
            "reward_mean_abs_diff": round(float((p32 - p16).abs().mean()), 6),
            "dynamics_frame_max_abs_diff_0_255": round(float((f32 - f16).abs().max()) * 255, 4),
            "dynamics_frame_mean_abs_diff_0_255": round(float((f32 - f16).abs().mean()) * 255, 4),
            "pairs": int(p32.numel()), "action_sequences": int(acts.shape[0])}


def _readme(manifest: dict) -> str:
    lines = ["# Demo checkpoints", "",
             "Loaded by `lorel serve --demo` (unless LOREL_REWARD_CHECKPOINT / LOREL_DYNAMICS_CHECKPOINT are set), so",
             "`POST /api/plan` answers on a fresh clone. Written by `lorel demo-models export` (lorel/demo/models.py),",
             "which rounds the weights to 16 bits; the planner loads them into fp32 models. Do not edit by hand:",
             "export again.", "",
             f"- dtype: {manifest['dtype']}",
             f"- commit: {manifest['commit'] or '(unknown)'}",
             f"- training command: `{manifest['command']}`",
             f"- exported: {manifest['exported_by']}", ""]
    for family in FAMILIES:
        m = manifest["models"][family]
        lines += [f"## {family}: {m['model_class']} at step {m['step']}", "",
                  f"- {family}/model.safetensors: {m['weights_bytes']:,} bytes ({m['fp32_tensor_bytes']:,} in fp32)",
                  f"- sha256 {m['sha256']}",
                  f"- snapshot: {(m.get('snapshot') or {}).get('content_hash', '?')}, cameras {m.get('cameras')}, "
                  f"{m.get('image_size')} px"]
        held = m.get("held_out") or {}
        for split in ("test", "val"):
            figs = held.get(split)
            if isinstance(figs, dict):
                shown = ", ".join(f"{k} {v:.4g}" for k, v in figs.items() if isinstance(v, (int, float)))
                lines.append(f"- held-out {split}: {shown}")
        if not held:
            lines.append("- held-out figures: none (the source was not a run folder with summary.json)")
        lines.append("")
    r = manifest.get("rounding")
    if r:
        lines += ["## What 16 bits change", "", f"On {r['scene']}:", "",
                  f"- reward probability: max |fp32 - {manifest['dtype']}| {r['reward_max_abs_diff']}, "
                  f"mean {r['reward_mean_abs_diff']} ({r['pairs']} pairs)",
                  f"- dynamics predicted frame (0-255): max {r['dynamics_frame_max_abs_diff_0_255']}, "
                  f"mean {r['dynamics_frame_mean_abs_diff_0_255']} ({r['action_sequences']} action sequences)", ""]
    return "\n".join(lines)


def export_demo_models(reward: str | os.PathLike, dynamics: str | os.PathLike, out: str | os.PathLike, *,
                       command: str, dtype: str = "bf16", commit: str | None = None, cache_dir=None,
                       measure: bool = True) -> dict:
    """Write ``out``/reward, ``out``/dynamics, manifest.json and README.md from two runs (or checkpoint folders).

    The folder is built beside ``out`` and swapped in whole, so a failed export leaves the old one."""
    if dtype not in DEMO_DTYPES:
        raise DemoModelsError(f"dtype {dtype!r}: choose one of {', '.join(DEMO_DTYPES)}")
    if not command.strip():
        raise DemoModelsError("--command: say which command trained the models (it goes into the manifest)")
    out = Path(out)
    commit = git_commit() if commit is None else commit
    export = {"commit": commit, "command": command}
    manifest = {"format": "lorel-demo-models/1", "dtype": dtype, "commit": commit, "command": command,
                "exported_by": f"lorel demo-models export (torch {torch.__version__}, {platform.machine()})",
                "models": {}}
    with atomic_dir(out) as tmp:
        for family, src in (("reward", reward), ("dynamics", dynamics)):
            manifest["models"][family] = _convert(src, family, DEMO_DTYPES[dtype], tmp / family, export)
        r, d = manifest["models"]["reward"], manifest["models"]["dynamics"]
        if (r["image_size"], len(r["cameras"] or [])) != (d["image_size"], len(d["cameras"] or [])):
            raise DemoModelsError(f"the reward model sees {r['cameras']} at {r['image_size']} px but the dynamics "
                                  f"model {d['cameras']} at {d['image_size']} px; export two models of one snapshot")
        if measure:
            manifest["rounding"] = measure_rounding(reward, dynamics, tmp, cache_dir=cache_dir)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, default=str) + "\n")
        (tmp / "README.md").write_text(_readme(manifest))
    return manifest
