"""`lorel qc`: the reward model checks the crowd (score), gold episodes (gold), the informative queue order
(priorities). Joins `lorel` through the "lorel.commands" entry points, as app.cli does."""

from __future__ import annotations

import argparse


def _score(args) -> int:
    from lorel.cli import CLIError, print_json

    from .cli import _settings, _store
    from .qc import QCError, score_labels

    settings = _settings(args)
    checkpoint = args.checkpoint or settings.reward_checkpoint
    if checkpoint is None:
        raise CLIError("give --checkpoint RUN (or set LOREL_REWARD_CHECKPOINT)")
    store = _store(settings)
    try:
        rep = score_labels(store, checkpoint, dataset=args.dataset, others=args.others, seed=args.seed,
                           rescore=args.rescore, device=args.device, progress=not args.quiet,
                           sources=tuple(args.source))
    except QCError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        store.dispose()
    print_json(rep.as_dict())
    return 1 if rep.problems and not rep.scored else 0


def _gold(args) -> int:
    from lorel.cli import CLIError, print_json
    from sqlalchemy import select

    from .cli import _settings, _store
    from .db import os_user
    from .gold import GoldError, add_gold, pick_episodes, remove_gold
    from .models import Dataset, Episode, GoldEpisode

    store = _store(_settings(args))
    try:
        with store.writing() as s:
            if args.gold_command == "list":
                rows = s.execute(select(GoldEpisode, Episode.key, Dataset.name)
                                 .join(Episode, Episode.id == GoldEpisode.episode_id)
                                 .join(Dataset, Dataset.id == Episode.dataset_id).order_by(GoldEpisode.episode_id))
                print_json([{"episode_id": g.episode_id, "key": key, "dataset": ds, "instruction": g.instruction,
                             "source": g.source} for g, key, ds in rows])
                return 0
            ids = list(args.episode or [])
            if args.dataset:
                if args.count is None:
                    raise CLIError("--dataset needs --count (how many of its episodes become gold)")
                ids += pick_episodes(s, args.dataset, args.count, args.seed)
            if not ids:
                raise CLIError("name episodes with --episode ID or --dataset D --count N")
            if args.gold_command == "add":
                n = add_gold(s, ids, created_by=f"cli:{os_user()}", instruction=args.instruction)
                print_json({"added": n, "episodes": sorted(set(ids))})
            else:
                print_json({"removed": remove_gold(s, ids)})
    except GoldError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        store.dispose()
    return 0


def _priorities(args) -> int:
    from lorel.cli import CLIError, print_json

    from .cli import _settings, _store
    from .label_order import OrderError, compute_priorities
    from .qc import QCError

    store = _store(_settings(args))
    try:
        print_json(compute_priorities(store, args.dataset, method=args.method, checkpoint=args.checkpoint,
                                      progress=not args.quiet))
    except (OrderError, QCError) as exc:
        raise CLIError(str(exc)) from exc
    finally:
        store.dispose()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import _common
    from .qc import DEFAULT_OTHERS

    p = sub.add_parser("qc", help="crowd checks: reward scores of labels, gold episodes, label priorities")
    qsub = p.add_subparsers(dest="qc_command", required=True)

    q = qsub.add_parser("score", help="score labels with a reward checkpoint on their own and K other episodes "
                                      "(resumable; the admin page lists the flagged ones)")
    _common(q)
    q.add_argument("--checkpoint", help="reward run folder (its best/) or checkpoint folder; default: "
                                        "LOREL_REWARD_CHECKPOINT")
    q.add_argument("--dataset", help="only this dataset (default: all)")
    q.add_argument("--others", type=int, default=DEFAULT_OTHERS, help="other episodes each label is scored on")
    q.add_argument("--seed", type=int, default=0, help="draws the other episodes")
    q.add_argument("--source", nargs="+", choices=["human", "procedural"], default=["human"])
    q.add_argument("--rescore", action="store_true", help="score again labels that have a score from this checkpoint")
    q.add_argument("--device", default="cpu")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_score)

    g = qsub.add_parser("gold", help="gold episodes (known labels mixed into crowd studies): add, remove, list")
    gsub = g.add_subparsers(dest="gold_command", required=True)
    for name in ("add", "remove", "list"):
        x = gsub.add_parser(name)
        _common(x)
        if name != "list":
            x.add_argument("--episode", type=int, action="append", help="episode id (repeatable)")
            x.add_argument("--dataset", help="draw --count episodes with a procedural label from this dataset")
            x.add_argument("--count", type=int)
            x.add_argument("--seed", type=int, default=0)
        if name == "add":
            x.add_argument("--instruction", help="the gold label (default: each episode's procedural label)")
        x.set_defaults(func=_gold)

    r = qsub.add_parser("priorities", help="compute the informative queue order's episode priorities")
    _common(r)
    r.add_argument("--dataset", required=True)
    r.add_argument("--method", choices=["rarity", "uncertainty"], default="rarity")
    r.add_argument("--checkpoint", help="reward checkpoint (method uncertainty)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_priorities)
