"""How well a trained reward ranks fresh random episodes under rephrased instructions.

For every evaluation task and every phrase of every category of the rephrasing suite
(lorel/eval/rephrasings.json), each fresh random-policy episode is scored by
R(first frame, last frame, phrase), and the scores are ranked against the simulator's success
check of that task in that episode (ROC AUC). A category's AUC is the mean over the six
tasks; its spread is over the category's phrase slots (slot j = the j-th phrase of every task,
the file lists them in the same style order). The difference from the original
instructions has a 95 % CI from a paired bootstrap over episodes: every resample redraws
the episodes once and recomputes all AUCs of all checkpoints on it, so the
checkpoints, categories and the original are compared on the same draws.
Checkpoints labelled GROUP/NAME (e.g. minilm/seed0) are averaged per group (training
seeds of one method), and each later group is compared with the first.
docs/rephrasing_auc.md describes the protocol and the figures.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..core.atomic import atomic_path, atomic_write_text, save_figure
from ..envs import TASKS
from ..reward.report import _fresh_episodes
from ..reward.scorer import RewardScorer, load_reward, to_model_images
from ..reward.train import roc_auc_rows as auc_rows  # one AUC per row (tasks x phrases)
from .harness import CATEGORIES, POOLED, rephrasings

# Collection uses episode seeds 0..49,999 (lorel/data/collect.py) and the reward report's fresh
# episodes start at 900,000,000; this stream starts elsewhere so neither overlaps it.
DEFAULT_SEED = 800_000_000
CHUNK = 50  # episodes a cache file; a stopped run keeps every finished chunk
REPHRASED = [c for c in CATEGORIES if c != "original"]


class RephrasingAUCError(ValueError):
    """Bad input (missing checkpoint, unusable folder, cache of another protocol); the message says which."""


@dataclass
class Episodes:
    s0: np.ndarray       # (N, V, H, W, 3) uint8 first frames
    sT: np.ndarray       # (N, V, H, W, 3) uint8 last frames
    success: np.ndarray  # (N, 6) bool, TASKS order
    meta: dict


def _episode_meta(seed: int, cameras, image_size: int, steps: int, chunk: int, mug_slides: str) -> dict:
    return {"format": "lorel-rephrasing-episodes/1", "seed_start": int(seed), "chunk": int(chunk),
            "cameras": list(cameras), "image_size": int(image_size), "steps": int(steps),
            "mug_slides": mug_slides, "policy": "uniform_random", "tasks": list(TASKS)}


def fresh_episodes(folder: str | os.PathLike, n: int, *, seed: int = DEFAULT_SEED, cameras=("lorel_front",),
                   image_size: int = 64, steps: int = 20, chunk: int = CHUNK, progress: bool = True,
                   mug_slides: str | None = None) -> Episodes:
    """Episodes seed .. seed+n-1, collected in chunks of ``chunk`` episodes into ``folder`` (each chunk written
    atomically) in the scene variant ``mug_slides`` (default: the scene's default); a rerun loads the chunks
    already there and collects only the missing ones."""
    from ..envs import DEFAULT_MUG_SLIDES

    mug_slides = mug_slides or DEFAULT_MUG_SLIDES
    if n < 1 or chunk < 1:
        raise RephrasingAUCError(f"need at least one episode and chunk size, got {n} and {chunk}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise RephrasingAUCError(f"{folder}: exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    meta = _episode_meta(seed, cameras, image_size, steps, chunk, mug_slides)
    meta_path = folder / "meta.json"
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError as exc:
            raise RephrasingAUCError(f"{meta_path}: unreadable ({exc}); remove the folder to collect anew") from exc
        if old != meta:
            diff = {k: (old.get(k), v) for k, v in meta.items() if old.get(k) != v}
            raise RephrasingAUCError(f"{folder}: cached episodes were collected with other settings {diff} "
                                     f"(cached, requested); use another --out or remove {folder}")
    else:
        atomic_write_text(meta_path, json.dumps(meta, indent=1))
    chunks = []
    n_chunks = -(-n // chunk)
    bar = tqdm(total=n, desc="fresh episodes", unit="ep", disable=not progress)
    for k in range(n_chunks):
        path = folder / f"chunk_{k:05d}.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    c = {key: z[key] for key in ("s0", "sT", "success", "seeds")}
            except (OSError, ValueError, KeyError) as exc:
                raise RephrasingAUCError(f"{path}: unreadable cache chunk ({exc}); delete it to collect it again") \
                    from exc
            if c["seeds"][0] != seed + k * chunk or len(c["seeds"]) != chunk:
                raise RephrasingAUCError(f"{path}: holds seeds {c['seeds'][0]}.. not those of chunk {k}")
        else:
            first = seed + k * chunk
            s0, sT, st0, stT, _ = _fresh_episodes(chunk, first, cameras, image_size, steps, progress=False,
                                                  mug_slides=mug_slides)
            success = np.array([[t.success(a, b) for t in TASKS.values()] for a, b in zip(st0, stT)], bool)
            c = {"s0": s0, "sT": sT, "success": success, "seeds": np.arange(first, first + chunk)}
            buf = io.BytesIO()
            np.savez(buf, **c)
            with atomic_path(path) as tmp:
                tmp.write_bytes(buf.getvalue())
        chunks.append(c)
        bar.update(min(chunk, n - k * chunk))
    bar.close()
    cat = {key: np.concatenate([c[key] for c in chunks])[:n] for key in ("s0", "sT", "success")}
    return Episodes(cat["s0"], cat["sT"], cat["success"], {**meta, "episodes": n,
                                                             "seeds": [int(seed), int(seed + n - 1)]})


def phrase_table() -> list[tuple[str, str, int, str]]:
    """(task, category, phrase index, phrase) for every phrase of the suite, in file order."""
    reph = rephrasings()
    rows = []
    for task in TASKS:
        for cat in CATEGORIES:
            for j, p in enumerate(reph[task][cat]):
                rows.append((task, cat, j, p))
    return rows


@torch.no_grad()
def score_phrases(scorer: RewardScorer, eps: Episodes, phrases: list[str], chunk: int = 256) -> np.ndarray:
    """(len(phrases), N) rewards R(s0, sT, phrase) for every episode.

    The image half of the classifier does not depend on the text, so it runs once per episode and
    only the head runs per phrase; the first rows are checked against the scorer's own forward."""
    model = scorer.model.eval()
    feats = []
    for i in range(0, len(eps.s0), chunk):
        s0 = to_model_images(eps.s0[i:i + chunk], scorer.views, scorer.image_size, scorer.device, "s0")
        sT = to_model_images(eps.sT[i:i + chunk], scorer.views, scorer.image_size, scorer.device, "sT")
        feats.append(model.image_features(s0, sT))
    f = torch.cat(feats)
    emb = scorer.encode(phrases)
    out = np.empty((len(phrases), len(f)), np.float32)
    for k in range(len(phrases)):
        z = torch.cat([f, emb[k].expand(len(f), -1)], dim=1)
        out[k] = torch.sigmoid(model.head(z).squeeze(1)).float().cpu().numpy()
    m = min(8, len(f))
    ref = scorer.score(eps.s0[:m], eps.sT[:m], emb[0]).cpu().numpy()
    if not np.allclose(ref, out[0, :m], atol=1e-4):
        raise RuntimeError("split scoring disagrees with RewardScorer.score (the classifier's forward changed?)")
    return out


def _nanmean(x) -> float:
    """Mean of the finite values; NaN (without numpy's warning) when there are none."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def _nanext(f, x) -> float:
    x = [v for v in x if np.isfinite(v)]
    return float(f(x)) if x else float("nan")


def _category_stats(auc: np.ndarray, table) -> dict:
    """auc: (P,) one AUC per phrase of ``table``; -> per category AUCs (tasks averaged)."""
    by = {}
    for (task, cat, j, _), a in zip(table, auc):
        by.setdefault(cat, {}).setdefault(j, {})[task] = a
    out = {}
    for cat in CATEGORIES:
        slots = [_nanmean(list(by[cat][j].values())) for j in sorted(by[cat])]
        out[cat] = np.array(slots)
    return out


def _summary(slot_aucs: dict) -> dict[str, float]:
    """Category means (mean over slots = mean over tasks of each task's phrase mean) and the pooled rephrasings."""
    means = {c: float(np.mean(v)) for c, v in slot_aucs.items()}
    means[POOLED] = float(np.mean(np.concatenate([slot_aucs[c] for c in REPHRASED])))
    return means


def _ci(x: np.ndarray) -> list[float | None]:
    x = x[np.isfinite(x)]
    return [round(float(np.percentile(x, 2.5)), 4), round(float(np.percentile(x, 97.5)), 4)] if len(x) else [None, None]


def _r(x) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 4)


def specificity(scores: np.ndarray, success: np.ndarray, table) -> dict:
    """How much the reward reads the instruction: per task, the AUC of its own original instruction minus the
    mean AUC of the other five tasks' original instructions, both against this task's success. A reward that
    ignores the text scores 0 here, and then cannot lose anything on rephrasings either."""
    rows = {t: i for i, (t, c, _, _) in enumerate(table) if c == "original"}
    tasks = list(TASKS)
    per_task, cross = {}, {}
    for k, t in enumerate(tasks):
        lab = np.broadcast_to(success[:, k], (len(tasks), success.shape[0]))
        auc = auc_rows(scores[[rows[u] for u in tasks]], lab)
        per_task[t] = _r(auc[k] - _nanmean(np.delete(auc, k)))
        cross[t] = {u: _r(a) for u, a in zip(tasks, auc)}
    vals = [v for v in per_task.values() if v is not None]
    # cross[task][u]: AUC of task u's original instruction against ``task``'s success.
    return {"mean": _r(np.mean(vals)) if vals else None, "tasks": per_task, "cross_auc": cross}


def group_of(label: str) -> str:
    return label.split("/", 1)[0] if "/" in label else "all"


def analyse(scores: dict[str, np.ndarray], success: np.ndarray, table, *, bootstrap: int = 1000, seed: int = 0,
            progress: bool = True) -> dict:
    """scores: label -> (P, N) rewards of each phrase of ``table``; success: (N, 6) bool."""
    task_col = {t: i for i, t in enumerate(TASKS)}
    labels = success[:, [task_col[t] for t, *_ in table]].T  # (P, N)
    n = success.shape[0]
    res: dict = {"checkpoints": {}, "bootstrap": {"resamples": bootstrap, "seed": seed,
                                                  "method": "paired percentile bootstrap over episodes"}}
    point = {}
    for name, sc in scores.items():
        auc = auc_rows(sc, labels)
        slots = _category_stats(auc, table)
        point[name] = _summary(slots)
        per_task = {}
        for (task, cat, j, phrase), a in zip(table, auc):
            per_task.setdefault(cat, {}).setdefault(task, []).append(a)
        res["checkpoints"][name] = {
            "phrases": [{"task": t, "category": c, "index": j, "phrase": p, "auc": _r(a)}
                        for (t, c, j, p), a in zip(table, auc)],
            "categories": {c: {"auc": _r(point[name][c]), "slot_auc": [_r(v) for v in slots[c]],
                               "slot_mean": _r(np.mean(slots[c])), "slot_sd": _r(np.std(slots[c], ddof=1))
                               if len(slots[c]) > 1 else None,
                               "slot_min": _r(np.min(slots[c])), "slot_max": _r(np.max(slots[c])),
                               "phrase_min": _r(_nanext(min, [a for v in per_task[c].values() for a in v])),
                               "phrase_max": _r(_nanext(max, [a for v in per_task[c].values() for a in v])),
                               "tasks": {t: _r(_nanmean(v)) for t, v in per_task[c].items()}}
                           for c in CATEGORIES},
            "rephrased_pooled_auc": _r(point[name][POOLED]),
            "text_specificity": specificity(sc, success, table),
        }
    names = list(scores)
    rng = np.random.default_rng(seed)
    keys = REPHRASED + [POOLED]
    boot = {name: {k: np.full(bootstrap, np.nan) for k in keys + ["original"]} for name in names}
    for b in tqdm(range(bootstrap), desc="bootstrap", disable=not progress or bootstrap == 0):
        idx = rng.integers(0, n, n)
        lab = labels[:, idx]
        for name in names:
            s = _summary(_category_stats(auc_rows(scores[name][:, idx], lab), table))
            for k in keys + ["original"]:
                boot[name][k][b] = s[k]
    diffs = {}
    for name in names:
        diffs[name] = {k: {"auc": _r(point[name][k]), "minus_original": _r(point[name][k] - point[name]["original"]),
                           "ci95": _ci(boot[name][k] - boot[name]["original"])} for k in keys}
        diffs[name]["original"] = {"auc": _r(point[name]["original"]), "ci95_auc": _ci(boot[name]["original"])}
    # Groups: a label "GROUP/NAME" puts checkpoints (training seeds of one method) into one group, reported
    # as their mean; labels without "/" form one group. Later groups are compared with the first.
    groups: dict[str, list[str]] = {}
    for nm in names:
        groups.setdefault(group_of(nm), []).append(nm)
    gpoint = {g: {k: float(np.mean([point[nm][k] for nm in m])) for k in keys + ["original"]}
              for g, m in groups.items()}
    gboot = {g: {k: np.mean([boot[nm][k] for nm in m], axis=0) for k in keys + ["original"]}
             for g, m in groups.items()}
    res["groups"] = groups
    res["group_means"] = {}
    for g, m in groups.items():
        if len(m) > 1:
            gp, gb = gpoint[g], gboot[g]
            res["group_means"][g] = {k: {"auc": _r(gp[k]), "minus_original": _r(gp[k] - gp["original"]),
                                         "ci95": _ci(gb[k] - gb["original"])} for k in keys}
            res["group_means"][g]["original"] = {"auc": _r(gp["original"]), "ci95_auc": _ci(gb["original"])}
    g0 = names and group_of(names[0])
    res["group_differences"] = {
        g: {"versus": g0, **{k: {"difference": _r(gpoint[g][k] - gpoint[g0][k]),
                                 "ci95": _ci(gboot[g][k] - gboot[g0][k])} for k in ["original"] + keys}}
        for g in groups if g != g0}
    res["differences"] = diffs
    res["episodes"] = int(n)
    res["successes"] = {t: int(success[:, i].sum()) for t, i in task_col.items()}
    return res


def _f(x: float | None, fmt: str = ".3f") -> str:
    """A figure for the report; "n/a" where it is undefined (e.g. a task without successes among few episodes)."""
    return "n/a" if x is None else format(x, fmt)


def _with_ci(x: float | None, ci: list, fmt: str = "+.3f") -> str:
    return f"{_f(x, fmt)} [{_f(ci[0], fmt)}, {_f(ci[1], fmt)}]"


def markdown(res: dict) -> str:
    lines = [f"Fresh random-policy episodes: {res['episodes']} (seeds {res['seeds'][0]}..{res['seeds'][1]}); "
             f"successes a task: " + ", ".join(f"{t} {k}" for t, k in res["successes"].items()) + ".",
             f"AUC of R(s0, sT, phrase) against the simulator's success, averaged over the six tasks. "
             f"Spread: over the category's phrase slots (each slot averaged over tasks). "
             f"Difference from original: 95 % CI from a {res['bootstrap']['method']} "
             f"({res['bootstrap']['resamples']} resamples).", ""]
    for name, ck in res["checkpoints"].items():
        d = res["differences"][name]
        lines += [f"### {name}", "", "| category | AUC | phrase slots: mean ± sd [min, max] "
                  "| all (task, phrase) AUCs [min, max] | − original [95 % CI] |", "|---|---|---|---|---|"]
        for c in CATEGORIES:
            s = ck["categories"][c]
            spread = "(one phrase)" if s["slot_sd"] is None else \
                f"{_f(s['slot_mean'])} ± {_with_ci(s['slot_sd'], [s['slot_min'], s['slot_max']], '.3f')}"
            if c == "original":
                ci = d["original"]["ci95_auc"]
                diff = f"(AUC CI [{_f(ci[0])}, {_f(ci[1])}])"
            else:
                diff = _with_ci(d[c]["minus_original"], d[c]["ci95"])
            lines.append(f"| {c} | {_f(s['auc'])} | {spread} | [{_f(s['phrase_min'])}, {_f(s['phrase_max'])}] "
                         f"| {diff} |")
        p = d[POOLED]
        sp = ck["text_specificity"]
        lines += [f"| rephrased, pooled | {_f(p['auc'])} | | | {_with_ci(p['minus_original'], p['ci95'])} |", "",
                  f"Text specificity (own original instruction's AUC − the other tasks' instructions' AUC, on "
                  f"each task's success; 0 = the reward ignores the text): mean {_f(sp['mean'], '+.3f')}; " +
                  ", ".join(f"{t} {_f(v, '+.3f')}" for t, v in sp["tasks"].items()), ""]
    for g, d in res["group_means"].items():
        lines += [f"### {g}: mean of {len(res['groups'][g])} checkpoints ({', '.join(res['groups'][g])})", "",
                  "| category | AUC | − original [95 % CI] |", "|---|---|---|",
                  f"| original | {_f(d['original']['auc'])} | |"]
        for k in REPHRASED + [POOLED]:
            lines.append(f"| {k} | {_f(d[k]['auc'])} | {_with_ci(d[k]['minus_original'], d[k]['ci95'])} |")
        lines.append("")
    for g, v in res["group_differences"].items():
        lines += [f"### {g} − {v['versus']} (group means, same episodes, paired)", "",
                  "| category | difference [95 % CI] |", "|---|---|"]
        for k in ["original"] + REPHRASED + [POOLED]:
            lines.append(f"| {k} | {_with_ci(v[k]['difference'], v[k]['ci95'])} |")
        lines.append("")
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res["checkpoints"])
    fig, ax = plt.subplots(figsize=(1.9 * len(CATEGORIES) + 1.5, 4.2))
    width = 0.8 / len(names)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, nm in enumerate(names):
        cats = res["checkpoints"][nm]["categories"]
        for i, c in enumerate(CATEGORIES):
            x0 = i - 0.4 + width * (k + 0.5)
            slots = [v for v in cats[c]["slot_auc"] if v is not None]
            jitter = np.linspace(-width * 0.3, width * 0.3, len(slots)) if len(slots) > 1 else [0.0]
            ax.scatter(np.asarray(jitter) + x0, slots, s=14, color=colors[k % len(colors)], alpha=0.8,
                       label=nm if i == 0 else None, zorder=3)
            ax.hlines(cats[c]["auc"], x0 - width * 0.42, x0 + width * 0.42, color=colors[k % len(colors)], lw=2)
    ax.axhline(0.5, color="k", ls=":", lw=0.8)
    ax.set_xticks(range(len(CATEGORIES)), [c.replace("_", "\n") for c in CATEGORIES], fontsize=8)
    ax.set_ylabel("AUC vs simulator success (mean of 6 tasks)")
    ax.set_title(f"Rephrasings: one dot a phrase slot, bar = category mean ({res['episodes']} fresh episodes)",
                 fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    save_figure(fig, path)


def _snapshot_steps(cfg: dict) -> int | None:
    try:
        m = json.loads((Path(cfg["snapshot"]["path"]) / "manifest.json").read_text())
        return int(m["frames_shape"][2]) - 1
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return None


def run(checkpoints: list[str], out: str | os.PathLike, *, labels: list[str] | None = None,
        episodes: int = 600, seed: int = DEFAULT_SEED, steps: int | None = None, bootstrap: int = 1000,
        boot_seed: int = 0, episodes_dir: str | os.PathLike | None = None, chunk: int = CHUNK,
        device: str = "cpu", progress: bool = True) -> dict:
    """Scores every checkpoint on the same fresh episodes; writes rephrasing_auc.{json,md,png} and
    phrase_auc.csv into ``out`` (atomically). Episodes are cached in ``episodes_dir`` (default out/episodes)."""
    from ..core.checkpoint import CheckpointError, trained_scene

    if not checkpoints:
        raise RephrasingAUCError("give at least one reward checkpoint")
    labels = list(labels or [])
    if labels and len(labels) != len(checkpoints):
        raise RephrasingAUCError(f"{len(labels)} label(s) for {len(checkpoints)} checkpoint(s)")
    if not labels:
        labels = [Path(c).resolve().name for c in checkpoints]
    if len(set(labels)) != len(labels):
        raise RephrasingAUCError(f"checkpoint labels must differ, got {labels}; pass --label for each")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RephrasingAUCError(f"{out}: exists and is not a folder")
    scorers = {}
    for lab, ck in zip(labels, checkpoints):
        if not Path(ck).is_dir():
            raise RephrasingAUCError(f"{ck}: no such checkpoint folder")
        try:
            scorers[lab] = load_reward(ck, device=device)
        except (CheckpointError, OSError, ValueError) as exc:
            raise RephrasingAUCError(f"{ck}: cannot load the reward checkpoint ({exc})") from exc
    first = next(iter(scorers.values()))
    cameras = first.config.get("cameras", ["lorel_front"])
    for lab, s in scorers.items():
        if (s.views, s.image_size, s.config.get("cameras", cameras)) != (first.views, first.image_size, cameras):
            raise RephrasingAUCError(f"checkpoint {lab!r} sees other images ({s.views} view(s) of {s.image_size} px) "
                                     f"than {labels[0]!r}; score them in separate runs")
    scenes = {}  # the fresh episodes are collected in the scene the rewards were trained in
    for lab, s in scorers.items():
        scene = trained_scene(s.config)
        if scene is not None:
            scenes[lab] = str(scene)
    if len(set(scenes.values())) > 1:
        raise RephrasingAUCError("the checkpoints were trained in different mug-slide scenes ("
                                 + ", ".join(f"{k}: {v}" for k, v in scenes.items()) + "); score them in separate runs")
    scene = next(iter(scenes.values()), None)
    if steps is None:
        steps = _snapshot_steps(first.config)
    if steps is None:
        from ..envs.tabletop import HORIZON

        steps = HORIZON
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RephrasingAUCError(f"{out}: cannot create the output folder ({exc})") from exc
    eps = fresh_episodes(episodes_dir or out / "episodes", episodes, seed=seed, cameras=cameras,
                         image_size=first.image_size, steps=steps, chunk=chunk, progress=progress, mug_slides=scene)
    table = phrase_table()
    phrases = [p for *_, p in table]
    scores = {}
    for lab, s in tqdm(scorers.items(), desc="checkpoints", disable=not progress):
        scores[lab] = score_phrases(s, eps, phrases)
    res = analyse(scores, eps.success, table, bootstrap=bootstrap, seed=boot_seed, progress=progress)
    res["seeds"] = eps.meta["seeds"]
    res["episode_protocol"] = eps.meta
    res["checkpoint_paths"] = {lab: str(Path(ck).resolve()) for lab, ck in zip(labels, checkpoints)}
    res["checkpoint_info"] = {lab: {"step": s.config.get("step"), "text_encoder": s.config["text_encoder"].get("name"),
                                    "seed": s.config.get("train", {}).get("seed")} for lab, s in scorers.items()}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["checkpoint", "task", "category", "index", "phrase", "auc"])
    for lab, ck in res["checkpoints"].items():
        for r in ck["phrases"]:
            w.writerow([lab, r["task"], r["category"], r["index"], r["phrase"], "" if r["auc"] is None else r["auc"]])
    atomic_write_text(out / "phrase_auc.csv", buf.getvalue())
    atomic_write_text(out / "rephrasing_auc.md", markdown(res))
    plot(res, out / "rephrasing_auc.png")
    atomic_write_text(out / "rephrasing_auc.json", json.dumps(res, indent=1))
    return res
