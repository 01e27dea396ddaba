"""Reward-training throughput: cached instruction embeddings against re-encoding every batch.

The original code ran the frozen language model on each batch's instructions.
We encode every unique instruction once (lorel.text cache) and index a table.
Both variants run the same Trainer.train_step (same sampler, augmentation,
model, optimizer) in one process, alternating blocks so that load from other
processes hits both alike.

    python benchmarks/reward_throughput.py --snapshot /path/to/snapshot --steps 20
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from lorel.reward.train import TrainConfig, Trainer


def block(trainer: Trainer, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.train_step()
    return steps * trainer.sampler.batch_size / (time.perf_counter() - t0)


def text_only(trainer: Trainer, reps: int) -> tuple[float, float]:
    """Seconds per batch to produce the text embeddings alone, cached vs re-encoded."""
    texts = [[trainer.data.instructions[i] for i in trainer.sampler.sample().instruction] for _ in range(reps)]
    idx = [torch.tensor([trainer.data.instructions.index(t) for t in b]) for b in texts]
    t0 = time.perf_counter()
    for i in idx:
        trainer.text_table[i]
    cached = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for b in texts:
        trainer.encoder.encode_uncached(b)
    return cached, (time.perf_counter() - t0) / reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--snapshot", required=True)
    ap.add_argument("--steps", type=int, default=20, help="training steps per variant per round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--text-encoder", default=None)
    ap.add_argument("--n-pos", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        trainers = {}
        for name, cache in (("cached", True), ("re-encode", False)):
            cfg = TrainConfig(snapshot=args.snapshot, out=f"{tmp}/{name}", n_pos=args.n_pos, text_cache=cache,
                              text_encoder=args.text_encoder, threads=args.threads, progress=False, device="cpu")
            trainers[name] = Trainer(cfg)
        for t in trainers.values():  # warm-up: first-call allocations, the transformer loads
            block(t, 2)
        rates = {name: [] for name in trainers}
        for _ in range(args.rounds):
            for name, t in trainers.items():
                rates[name].append(block(t, args.steps))
        c_txt, u_txt = text_only(trainers["re-encode"], 10)

    enc = trainers["cached"].encoder
    print(f"text encoder: {enc.name} ({enc.dim}-d), batch {trainers['cached'].sampler.batch_size}, "
          f"{args.threads} thread(s), {args.rounds} x {args.steps} steps per variant")
    med = {k: statistics.median(v) for k, v in rates.items()}
    for name, v in rates.items():
        print(f"  {name:10s} {med[name]:8.1f} samples/s   (rounds: {', '.join(f'{x:.1f}' for x in v)})")
    print(f"  speed-up of the cache: {med['cached'] / med['re-encode']:.2f}x training throughput")
    print(f"  text side alone: {c_txt * 1e3:.3f} ms/batch cached vs {u_txt * 1e3:.1f} ms/batch re-encoded "
          f"({u_txt / max(c_txt, 1e-9):.0f}x)")


if __name__ == "__main__":
    main()
