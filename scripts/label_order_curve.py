"""Held-out reward accuracy against the number of labels: the informative queue order vs random order.

From a pool of simulated episodes (with procedural labels standing in for the crowd's), the first B episodes
of each order are labelled, a small reward model is trained on them (same steps and settings for every run),
and its balanced accuracy is measured on a fixed held-out snapshot (positives, flipped and different-
instruction negatives, lorel.reward.eval_pairs). The informative order is app.label_order's "rarity"
coverage order, the one `lorel qc priorities` stores for the queue. Runs are resumable (one folder each);
prints the table, writes summary.json and label_order_curve.png.

    python scripts/label_order_curve.py --pool POOL --test TEST --out OUT --budgets 40 80 160 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def read_pool(folder: Path):
    from tqdm import tqdm

    from lorel.data.episode import EpisodeReader

    files = sorted(folder.glob("*.mcap"))
    keys, labels, sigs = [], [], []
    from app.label_order import changes

    for f in tqdm(files, desc="pool", unit="ep"):
        with EpisodeReader(f) as r:
            ep = r.read()
        keys.append(f.stem)
        labels.append(str(ep.metadata["procedural_label"]))
        sigs.append(changes(ep.states[0], ep.states[-1]))
    return files, keys, labels, sigs


def write_subset(out: Path, files, keys, labels, idx) -> Path:
    from lorel.data.snapshot import EpisodeRef, LabelRow, write_snapshot

    if (out / "manifest.json").exists():
        return out
    refs = [EpisodeRef(keys[i], str(files[i])) for i in idx]
    rows = [LabelRow(episode_id=keys[i], instruction=labels[i], did_nothing=labels[i] == "do nothing") for i in idx]
    write_snapshot(out, refs, rows, source="label_order_curve", progress=False)
    return out


def held_out_accuracy(checkpoint: Path, test_snapshot: Path) -> dict:
    import torch

    from lorel.core.split import EpisodeSplit
    from lorel.reward import RewardData, eval_pairs, load_reward
    from lorel.reward.sampler import gather_frames
    from lorel.reward.train import binary_metrics

    scorer = load_reward(checkpoint)
    n = RewardData(test_snapshot, filter_do_nothing="off").frames.shape[0]
    # RewardData wants a training row: episode 0 stands in for it and is left out of the held-out pairs
    split = EpisodeSplit(train=np.zeros(1, np.int64), val=np.zeros(0, np.int64), test=np.arange(1, n), seed=0,
                         val_fraction=0.0, test_fraction=1.0)
    data = RewardData(test_snapshot, filter_do_nothing="off", split=split)
    ev = eval_pairs(data, "test", seed=7)
    emb = scorer.encode(data.instructions)
    logits = []
    for i in range(0, len(ev), 256):
        b = ev.subset(slice(i, i + 256))
        s0, s = gather_frames(data.frames, b)
        logits.append(scorer.logits(s0, s, emb[torch.from_numpy(b.instruction)]).cpu())
    m = binary_metrics(torch.cat(logits), torch.from_numpy(ev.label), torch.from_numpy(ev.kind))
    return {"pairs": int(len(ev)), **{k: round(float(v), 4) for k, v in m.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pool", required=True, help="folder of simulated episodes to label from")
    p.add_argument("--test", required=True, help="folder of held-out simulated episodes")
    p.add_argument("--out", required=True)
    p.add_argument("--budgets", type=int, nargs="+", default=[50, 100, 200])
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--conv-width", type=float, default=0.5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="one run per seed: the random order and the "
                                                                     "training's seed")
    args = p.parse_args(argv)

    from lorel.reward import TrainConfig, train

    from app.label_order import coverage_order

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files, keys, labels, sigs = read_pool(Path(args.pool))
    tfiles, tkeys, tlabels, _ = read_pool(Path(args.test))
    test_snap = write_subset(out / "test-snapshot", tfiles, tkeys, tlabels, range(len(tfiles)))
    informative = coverage_order(sigs)[0]
    names = ("random", "informative")
    results = []
    if max(args.budgets) > len(files):
        print(f"budget {max(args.budgets)} exceeds the pool's {len(files)} episodes", file=sys.stderr)
        return 2
    for budget, seed, name in [(b, s, n) for b in sorted(args.budgets) for s in args.seeds for n in names]:
        order = informative if name == "informative" else \
            [int(i) for i in np.random.default_rng(seed).permutation(len(files))]
        run = out / "runs" / f"{name}-{budget}-seed{seed}"
        done = run / "result.json"
        if done.is_file():
            results.append({**json.loads(done.read_text()), "seed": seed})
            continue
        idx = sorted(order[:budget])
        snap = write_subset(run / "snapshot", files, keys, labels, idx)
        cfg = TrainConfig(snapshot=str(snap), out=str(run / "reward"), steps=args.steps, seed=seed,
                          threads=args.threads, conv_width=args.conv_width, val_fraction=0.1,
                          test_fraction=0.0, eval_every=max(args.steps // 4, 1), progress=True,
                          resume=(run / "reward" / "last").exists())
        train(cfg)
        res = {"order": name, "labels": budget, "seed": seed,
               "distinct_changes": len({c for i in idx for c in sigs[i]}),
               "instructions": len({labels[i] for i in idx}), "held_out": held_out_accuracy(run / "reward",
                                                                                             test_snap)}
        done.write_text(json.dumps(res, indent=2) + "\n")
        results.append(res)
        print(json.dumps(res))
    summary = {"pool": str(args.pool), "pool_episodes": len(files), "test": str(args.test),
               "test_episodes": len(tfiles), "steps": args.steps, "conv_width": args.conv_width, "seeds": args.seeds,
               "results": results}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, name in enumerate(names):
        rs = [r for r in results if r["order"] == name]
        xs = sorted({r["labels"] for r in rs})
        mean = [float(np.mean([r["held_out"]["bal_acc"] for r in rs if r["labels"] == x])) for x in xs]
        line, = ax.plot(xs, mean, "-", label=f"{name} (mean of {len(args.seeds)} seed(s))")
        ax.scatter([r["labels"] for r in rs], [r["held_out"]["bal_acc"] for r in rs], color=line.get_color(), s=14)
    ax.set_xlabel("labels")
    ax.set_ylabel("held-out balanced accuracy")
    ax.set_title(f"reward accuracy vs labels ({args.steps} steps a run)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "label_order_curve.png", dpi=120)
    print(f"{'order':12s} {'labels':>6s} {'seed':>4s} {'bal_acc':>8s} {'acc':>6s} {'auc':>6s} {'changes':>8s}")
    for r in sorted(results, key=lambda r: (r["labels"], r["order"], r["seed"])):
        print(f"{r['order']:12s} {r['labels']:6d} {r['seed']:4d} {r['held_out']['bal_acc']:8.3f} "
              f"{r['held_out']['acc']:6.3f} {r['held_out']['auc']:6.3f} {r['distinct_changes']:8d}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
