"""What LCBC and LCRL share: labelled transitions of a snapshot, checkpoints, the metrics log, the policy base.

Training reads a snapshot's usable labels (episodes flagged "did nothing" /
"can't tell" dropped by default), splits the labelled episodes 90/10 with a
seed, and draws (label row, time step) pairs. Every instruction is encoded once
by the frozen text encoder before training. Every random choice of step k
comes from a generator seeded by (seed, k), so a resumed run takes exactly the
batches the uninterrupted one would have.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from safetensors.torch import load_file, safe_open, save_file

from ..data.snapshot import Snapshot
from .nets import MODEL_CLASSES, to_float_images

FORMAT = "lorel-baseline/1"
WEIGHTS, CONFIG, TRAIN_STATE = "model.safetensors", "config.json", "train_state.pt"
METRICS, CURVE = "metrics.csv", "curve.png"


class BaselineError(ValueError):
    """Bad input to a baseline (message names the file or setting)."""


@dataclass
class CommonConfig:
    snapshot: str
    out: str
    steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-4  # FACTS' 1e-5 is the reward's; far too slow for a few thousand CPU steps
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    seed: int = 0
    val_fraction: float = 0.1
    split_seed: int = 0
    drop_flagged: bool = True  # Snapshot.usable_labels(drop_flagged)
    val_samples: int = 1024  # held-out (label, step) pairs scored at each evaluation
    eval_every: int = 250
    log_every: int = 25
    ckpt_every: int = 250
    max_minutes: float = 0.0  # stop (and save) after this wall time; 0 = no limit
    text_encoder: str | None = None  # None = bundled all-MiniLM-L6-v2
    pooling: str = "mean"
    # model shape (FACTS' encoder: latent 128, FC 512 x 4; head L, L, L)
    latent: int = 128
    fc_width: int = 512
    fc_layers: int = 4
    head_width: int = 128
    head_layers: int = 3
    conv_width: float = 1.0  # channel multiplier of the conv stack (1 = FACTS)
    device: str = "cpu"
    threads: int = 0  # torch CPU threads; 0 = leave as is
    progress: bool = True

    # settings that may change when a run is resumed (everything else must match)
    RESUMABLE_CHANGES = ("out", "steps", "max_minutes", "eval_every", "log_every", "ckpt_every", "device",
                         "threads", "progress", "snapshot")

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or self.lr <= 0:
            raise BaselineError("steps must be >= 0, batch_size >= 1 and lr > 0")
        for name in ("eval_every", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise BaselineError(f"{name} must be >= 1")


def split_episodes(episodes: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, held-out); a pure function so evaluation can redo it."""
    if not 0.0 <= val_fraction < 1.0:
        raise BaselineError(f"val_fraction must be in [0, 1), got {val_fraction}")
    episodes = np.unique(np.asarray(episodes, np.int64))
    perm = np.random.default_rng(seed).permutation(len(episodes))
    n_val = int(round(len(episodes) * val_fraction))
    if val_fraction > 0 and len(episodes) >= 2:
        n_val = max(1, n_val)
    return np.sort(episodes[perm[n_val:]]), np.sort(episodes[perm[:n_val]])


def digest(idx: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(idx, np.int64).tobytes()).hexdigest()[:16]


def step_generator(seed: int, step: int, salt: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1_009 + salt)


class LabelledTransitions:
    """Label rows of a snapshot as arrays, with the frames gathered per batch from the memmap.

    rows: episode index and instruction index per usable label row; texts: the
    unique instructions; text_emb (U, D) their embeddings. ``ep_texts[e]`` is
    the set of instruction indices labelling episode e (for choosing negatives).
    """

    def __init__(self, snap: Snapshot, cfg: CommonConfig, encoder):
        rows = snap.usable_labels(drop_flagged=cfg.drop_flagged)
        if not rows:
            flagged = sum(r["did_nothing"] or r["cant_tell"] for r in snap.labels)
            raise BaselineError(
                f"{snap.path}: no usable labels to train on ({len(snap.labels)} label rows, {flagged} flagged "
                f"did_nothing/cant_tell{' and dropped' if cfg.drop_flagged else ''}); label episodes first")
        n, self.views, self.frames_per_episode, self.height, self.width, _ = snap.frames.shape
        if self.frames_per_episode < 2:
            raise BaselineError(f"{snap.path}: episodes have {self.frames_per_episode} frame(s); need at least 2")
        if snap.actions.shape[1] != self.frames_per_episode - 1:
            raise BaselineError(f"{snap.path}: {self.frames_per_episode} frames but {snap.actions.shape[1]} "
                                "actions per episode (expected one more frame than actions)")
        if self.height != self.width:
            raise BaselineError(f"{snap.path}: frames are {self.height}x{self.width}; the encoder needs square frames")
        self.snap = snap
        self.frames = snap.frames
        self.actions = snap.actions
        self.action_dim = int(snap.actions.shape[2])
        self.texts = sorted({r["instruction"] for r in rows})
        tindex = {t: i for i, t in enumerate(self.texts)}
        self.row_ep = np.array([r["episode_index"] for r in rows], np.int64)
        self.row_text = np.array([tindex[r["instruction"]] for r in rows], np.int64)
        self.ep_texts: dict[int, set[int]] = {}
        for e, t in zip(self.row_ep, self.row_text):
            self.ep_texts.setdefault(int(e), set()).add(int(t))
        self.train_eps, self.val_eps = split_episodes(self.row_ep, cfg.val_fraction, cfg.split_seed)
        train_set = set(self.train_eps.tolist())
        in_train = np.array([e in train_set for e in self.row_ep])
        self.train_rows = np.flatnonzero(in_train)
        self.val_rows = np.flatnonzero(~in_train)
        self.text_emb = encoder.encode(self.texts).float()

    @property
    def steps_per_episode(self) -> int:
        return self.frames_per_episode - 1

    def gather(self, eps: np.ndarray, t: np.ndarray) -> torch.Tensor:
        """uint8 frames (B, V, H, W, 3) of episodes eps at time steps t."""
        return torch.from_numpy(np.ascontiguousarray(self.frames[eps, :, t]))

    def batch(self, rows: np.ndarray, t: np.ndarray, text_idx: np.ndarray | None = None, *,
              next_frame: bool = False, device="cpu") -> dict:
        """Float images, actions and text embeddings of label rows at steps t (text_idx overrides the label)."""
        eps = self.row_ep[rows]
        text_idx = self.row_text[rows] if text_idx is None else text_idx
        out = {"s0": to_float_images(self.gather(eps, np.zeros_like(t))).to(device),
               "s": to_float_images(self.gather(eps, t)).to(device),
               "a": torch.from_numpy(np.ascontiguousarray(self.actions[eps, t])).float().to(device),
               "text": self.text_emb[torch.from_numpy(text_idx)].to(device)}
        if next_frame:
            out["s1"] = to_float_images(self.gather(eps, t + 1)).to(device)
        return out

    def describe(self) -> dict:
        return {"label_rows": int(len(self.row_ep)), "unique_instructions": len(self.texts),
                "train_episodes": int(len(self.train_eps)), "val_episodes": int(len(self.val_eps)),
                "train_rows": int(len(self.train_rows)), "val_rows": int(len(self.val_rows)),
                "val_digest": digest(self.val_eps)}


def pick_text_negatives(data: LabelledTransitions, rows: np.ndarray, g: torch.Generator,
                        pool: np.ndarray, tries: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """For each row, an instruction of another row of ``pool`` that does not label the row's episode.

    Returns (text indices, ok mask); ok is False where no such instruction was found in ``tries`` draws
    (e.g. every episode has the same label), and the caller must not treat that sample as a negative.
    """
    cand = torch.randint(len(pool), (len(rows), tries), generator=g).numpy()
    texts = data.row_text[pool[cand]]  # (B, tries)
    out = data.row_text[rows].copy()
    ok = np.zeros(len(rows), bool)
    for i, r in enumerate(rows):
        own = data.ep_texts[int(data.row_ep[r])]
        for t in texts[i]:
            if int(t) not in own:
                out[i], ok[i] = t, True
                break
    return out, ok


# ---- checkpoints -----------------------------------------------------------------------------------------------

def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(out: Path, model: torch.nn.Module, config: dict, train_state: dict | None) -> None:
    """Weights, then train state, then config last: the step in the weights' metadata must match the config's,
    so a crash mid-write is detected at load instead of mixing two steps."""
    out.mkdir(parents=True, exist_ok=True)
    step = int(config["step"])
    if train_state is not None:
        tmp = out / f".{TRAIN_STATE}.tmp-{os.getpid()}"
        torch.save({**train_state, "step": step}, tmp)
        os.replace(tmp, out / TRAIN_STATE)
    tmp = out / f".{WEIGHTS}.tmp-{os.getpid()}"
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(weights, str(tmp), metadata={"format": FORMAT, "step": str(step)})
    os.replace(tmp, out / WEIGHTS)
    full = {"format": FORMAT, "model_class": type(model).__name__, "model": model.hparams, **config}
    _atomic_write_text(out / CONFIG, json.dumps(full, indent=2, default=str))


def read_config(path: str | os.PathLike) -> dict:
    path = Path(path)
    cf = path / CONFIG
    if not cf.is_file():
        raise BaselineError(f"{path}: not a baseline checkpoint (no {CONFIG}); train one with "
                            "`lorel baselines train-lcbc` or `train-lcrl`")
    try:
        cfg = json.loads(cf.read_text())
    except ValueError as exc:
        raise BaselineError(f"{cf}: unreadable ({exc})") from exc
    if cfg.get("format") != FORMAT:
        raise BaselineError(f"{cf}: format {cfg.get('format')!r} is not {FORMAT!r}")
    if cfg.get("model_class") not in MODEL_CLASSES:
        raise BaselineError(f"{cf}: unknown model class {cfg.get('model_class')!r}")
    return cfg


def load_model(path: str | os.PathLike, device="cpu") -> tuple[torch.nn.Module, dict]:
    path = Path(path)
    cfg = read_config(path)
    wf = path / WEIGHTS
    if not wf.is_file():
        raise BaselineError(f"{path}: missing {WEIGHTS}")
    try:
        with safe_open(str(wf), "pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(wf), device="cpu")
    except Exception as exc:  # safetensors raises its own error types
        raise BaselineError(f"{wf}: unreadable weights ({exc})") from exc
    if meta.get("step") != str(cfg.get("step")):
        raise BaselineError(f"{path}: weights are from step {meta.get('step')} but {CONFIG} says {cfg.get('step')} "
                            "(incomplete checkpoint write?)")
    model = MODEL_CLASSES[cfg["model_class"]](**cfg["model"])
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise BaselineError(f"{wf}: weights do not fit the model in {CONFIG} ({exc})") from exc
    return model.to(device).eval(), cfg


def load_train_state(path: Path) -> dict:
    f = path / TRAIN_STATE
    if not f.is_file():
        raise BaselineError(f"{path}: no {TRAIN_STATE}, cannot resume exactly")
    return torch.load(f, map_location="cpu", weights_only=True)


def check_resumable(prev: dict, cfg: CommonConfig, method: str, snapshot_hash: str, out: Path) -> None:
    if prev.get("method") != method:
        raise BaselineError(f"{out}: holds a {prev.get('method')!r} checkpoint, not {method!r}")
    if prev.get("snapshot_hash") != snapshot_hash:
        raise BaselineError(f"{out}: checkpoint was trained on snapshot {str(prev.get('snapshot_hash'))[:12]}, "
                            f"not {snapshot_hash[:12]} ({cfg.snapshot})")
    old = prev.get("train", {})
    for f in fields(cfg):
        if f.name in cfg.RESUMABLE_CHANGES or f.name not in old:
            continue
        if old[f.name] != getattr(cfg, f.name):
            raise BaselineError(f"{out}: cannot resume with {f.name}={getattr(cfg, f.name)!r}; the checkpoint used "
                                f"{old[f.name]!r}")


# ---- metrics log and learning curve ----------------------------------------------------------------------------

class MetricsLog:
    """Append-only CSV; on resume the rows after the checkpoint's step are dropped."""

    def __init__(self, path: Path, fields_: Sequence[str]):
        self.path, self.fields = path, list(fields_)

    def truncate(self, step: int) -> None:
        if not self.path.exists():
            return
        with open(self.path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in self.fields} for r in rows)
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.fields)
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in self.fields})

    def rows(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))


def plot_curve(log: MetricsLog, out_png: Path, title: str, panels: Sequence[tuple[str, Sequence[str]]],
               hlines: dict[str, float] | None = None, hline_panel: int = -1) -> None:
    """One panel per (y label, columns); reference levels as dashed lines on panel ``hline_panel``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = log.rows()
    if not rows:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.6), squeeze=False)
    for ax, (ylabel, cols) in zip(axes[0], panels):
        for c in cols:
            pts = [(int(r["step"]), float(r[c])) for r in rows if r.get(c)]
            if pts:
                ax.plot(*zip(*pts), "o-" if c.startswith("val") else "-", ms=3, lw=1, label=c)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
    for (name, y), ls in zip((hlines or {}).items(), ("--", ":", "-.")):
        axes[0][hline_panel].axhline(y, ls=ls, c="gray", lw=1, label=f"{name} ({y:.4g})")
    for ax in axes[0]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = out_png.with_name(f".{out_png.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out_png)


# ---- the trained policy ----------------------------------------------------------------------------------------

class Policy:
    """A trained baseline: ``encode(instructions) -> (N, D)``, ``act(s0, s, text_emb) -> (B, A)`` in [-1, 1].

    s0 (the trial's first image) and s (the current image) are uint8 (B, V, H, W, 3).
    Always eval mode and no_grad.
    """

    method = ""

    def __init__(self, model: torch.nn.Module, config: dict, path: Path, device="cpu", text_encoder=None):
        self.model = model.eval()
        self.config = config
        self.path = Path(path)
        self.device = torch.device(device)
        self.action_dim = int(config["model"]["action_dim"])
        self.views = int(config["model"]["views"])
        self.image_size = int(config["model"]["image_size"])
        self._text_encoder = text_encoder

    @property
    def version(self) -> str:
        return f"{self.method}@step{self.config['step']}/snapshot:{str(self.config.get('snapshot_hash', ''))[:12]}"

    @property
    def text_encoder(self):
        if self._text_encoder is None:
            from ..text import load_text_encoder

            te = self.config["text_encoder"]
            enc = load_text_encoder(te.get("name"), te.get("pooling", "mean"))
            if te.get("fingerprint") and enc.describe().get("fingerprint") != te["fingerprint"]:
                raise BaselineError(f"{self.path}: trained with text encoder {te.get('name')!r} fingerprint "
                                    f"{te['fingerprint']}, but the one on this machine is "
                                    f"{enc.describe().get('fingerprint')}")
            self._text_encoder = enc
        return self._text_encoder

    @property
    def text_dim(self) -> int:
        return int(self.config["model"]["text_dim"])

    def encode(self, instructions: list[str]) -> torch.Tensor:
        if isinstance(instructions, str):
            raise TypeError("encode takes a list of strings, not one string")
        return self.text_encoder.encode(list(instructions)).float()

    def _inputs(self, s0, s, text_emb) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s0, s = np.asarray(s0), np.asarray(s)
        want = (self.views, self.image_size, self.image_size, 3)
        for name, x in (("s0", s0), ("s", s)):
            if x.ndim != 5 or tuple(x.shape[1:]) != want:
                raise BaselineError(f"{name} must be uint8 (B, {', '.join(map(str, want))}), got shape {x.shape}")
            if x.dtype != np.uint8:
                raise BaselineError(f"{name} must be uint8 images, got {x.dtype}")
        if s0.shape[0] != s.shape[0]:
            raise BaselineError(f"s0 and s have different batch sizes ({s0.shape[0]} vs {s.shape[0]})")
        b = s.shape[0]
        t = torch.as_tensor(np.asarray(text_emb.cpu() if torch.is_tensor(text_emb) else text_emb, np.float32))
        if t.ndim == 1:
            t = t.unsqueeze(0)
        if t.ndim != 2 or t.shape[1] != self.text_dim or t.shape[0] not in (1, b):
            raise BaselineError(f"text_emb must be ({b}, {self.text_dim}) or ({self.text_dim},), got {tuple(t.shape)}")
        t = t.expand(b, -1)
        dev = self.device
        return (to_float_images(torch.from_numpy(np.ascontiguousarray(s0))).to(dev),
                to_float_images(torch.from_numpy(np.ascontiguousarray(s))).to(dev), t.to(dev))

    def act(self, s0, s, text_emb) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.path}, {self.version})"

