"""LCBC and LCRL: learning, checkpoints, exact resume, act(), TD targets, bad input."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lorel.baselines import BaselineError, LCBCConfig, LCRLConfig, load_policy, train_lcbc, train_lcrl
from lorel.baselines.common import LabelledTransitions
from lorel.core.checkpoint import CheckpointError
from lorel.core.split import split_episodes
from lorel.baselines.lcrl import LCRL, td_targets
from lorel.data.episode import Episode, read_episode, write_episode
from lorel.data.snapshot import EpisodeRef, LabelRow, Snapshot, write_snapshot

# Two instructions, each with its own fixed action; frames from t >= CUE_FROM carry a
# visible cue of the instruction, so both "which action" (LCBC) and "which instruction
# was completed" (LCRL) are learnable in a few dozen steps.
INSTR_A, INSTR_B = "open drawer", "turn faucet left"
ACTION_A = np.array([0.8, -0.5, 0.3, 0.0, 0.6], np.float32)
CUE_FROM = 10


@pytest.fixture(scope="module")
def conditioned_snapshot_path(sim_episode_dir, tmp_path_factory) -> Path:
    """The 48 fixture episodes relabelled A/B alternately, actions +-ACTION_A (+ noise), and a cue patch;
    two extra crowd 'do nothing' rows (flagged by an annotator) that training must skip."""
    rng = np.random.default_rng(0)
    ep_dir = tmp_path_factory.mktemp("cond-episodes")
    refs, labels = [], []
    for i, src in enumerate(sorted(Path(sim_episode_dir).glob("*.mcap"))):
        ep = read_episode(src)
        sign = 1.0 if i % 2 == 0 else -1.0
        actions = (sign * ACTION_A + rng.normal(0, 0.05, ep.actions.shape)).clip(-1, 1).astype(np.float32)
        frames = {}
        for cam, fr in ep.frames.items():
            fr = fr.copy()
            fr[CUE_FROM:, :12, :12] = 255 if sign > 0 else 0
            frames[cam] = fr
        path = ep_dir / src.name
        write_episode(path, Episode(frames=frames, actions=actions, states=ep.states, metadata=dict(ep.metadata)))
        refs.append(EpisodeRef(src.stem, str(path)))
        labels.append(LabelRow(src.stem, INSTR_A if sign > 0 else INSTR_B))
        if i < 2:
            labels.append(LabelRow(src.stem, "do nothing", source="human", did_nothing=True))
    return write_snapshot(tmp_path_factory.mktemp("cond") / "snapshot", refs, labels, source="test", progress=False)


# A narrow conv stack (a quarter of the channels) keeps each step ~5x cheaper; the tests check the machinery.
SMALL = dict(conv_width=0.25, fc_width=128, latent=32, head_width=32, action_embed=16)
FAST = dict(log_every=2, eval_every=4, ckpt_every=4, val_samples=64, progress=False, threads=1, batch_size=16)


def _small(cfg_cls):
    return {k: v for k, v in SMALL.items() if k in cfg_cls.__dataclass_fields__}


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _frames(snapshot_path, episodes, t):
    fr = Snapshot(snapshot_path).frames
    return np.asarray(fr[episodes, :, 0]), np.asarray(fr[episodes, :, t])


# ---- learning ---------------------------------------------------------------------------------------------------

def test_lcbc_learns_instruction_dependent_actions(conditioned_snapshot_path, text_encoder, tmp_path, output_dir):
    out = tmp_path / "lcbc"
    res = train_lcbc(LCBCConfig(str(conditioned_snapshot_path), str(out), steps=60, lr=1e-3, **_small(LCBCConfig),
                                **{**FAST, "eval_every": 30, "ckpt_every": 60, "log_every": 10, "batch_size": 32}),
                     text_encoder=text_encoder)
    assert res["data"]["label_rows"] == 48  # the two flagged crowd rows are not trained on
    rows = _rows(out / "metrics.csv")
    first, last = float(rows[0]["train_mse"]), float(rows[-1]["train_mse"])
    assert last < 0.5 * first, (first, last)
    # held out: far below what a constant action can do
    assert res["val"]["mse"] < 0.5 * res["reference"]["val_mse_mean_action"], res
    assert res["test"]["mse"] < 0.5 * res["reference"]["val_mse_mean_action"], res  # and on the test split
    assert (out / "learning_curve.png").stat().st_size > 0
    (output_dir / "baselines-lcbc-test-curve.png").write_bytes((out / "learning_curve.png").read_bytes())

    pol = load_policy(out, text_encoder=text_encoder)
    s0, s = _frames(conditioned_snapshot_path, [0, 0], 3)  # early frame: no cue yet, only language differs
    a = pol.act(s0, s, pol.encode([INSTR_A, INSTR_B]))
    assert np.sign(a[0, 0]) == np.sign(ACTION_A[0]) and np.sign(a[1, 0]) == -np.sign(ACTION_A[0]), a


def test_lcrl_learns_which_instruction_was_completed(conditioned_snapshot_path, text_encoder, tmp_path):
    snap = Snapshot(conditioned_snapshot_path)
    cfg = LCRLConfig(str(conditioned_snapshot_path), str(tmp_path / "lcrl"), steps=80, lr=2e-3, terminal_fraction=0.5,
                     **SMALL, **{**FAST, "eval_every": 40, "ckpt_every": 80, "log_every": 10, "batch_size": 32})
    data = LabelledTransitions(snap, cfg, text_encoder)
    torch.manual_seed(cfg.seed)
    algo = LCRL(cfg, data, torch.device("cpu"))  # the initial network of the training run below
    # fixed training transitions: last steps of training episodes, own label (target 1) and the other (target 0)
    rows = data.train_rows[:16]
    t = np.full(len(rows), data.steps_per_episode - 1)
    other = 1 - data.row_text[rows]  # two instructions: index 0 and 1
    rows2, t2 = np.concatenate([rows, rows]), np.concatenate([t, t])
    text2 = np.concatenate([data.row_text[rows], other])
    neg2 = np.concatenate([np.zeros(len(rows), bool), np.ones(len(rows), bool)])

    def terminal_loss():
        algo.model.eval()
        with torch.no_grad():
            loss, q, target = algo.td_loss(rows2, t2, text2, neg2, torch.Generator().manual_seed(0))
        assert torch.equal(target, torch.from_numpy((~neg2).astype(np.float32)))  # terminal: target = reward
        return loss.item(), q

    before, _ = terminal_loss()
    res = train_lcrl(cfg, text_encoder=text_encoder, keep_model=True)
    algo.model.load_state_dict(res["model"].state_dict())
    after, q = terminal_loss()
    assert after < 0.6 * before, (before, after)
    assert (q[: len(rows)] > q[len(rows):]).float().mean() > 0.9
    # held out: the own instruction's Q above the other's at the last transition
    assert res["val"]["final_acc"] >= 0.75, res["val"]
    assert res["val"]["q_final_own"] > res["val"]["q_final_neg"]
    assert {"train_loss", "val_td_bce", "val_v0_acc"} <= set(_rows(tmp_path / "lcrl" / "metrics.csv")[0])


# ---- checkpoints and resume -------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["lcbc", "lcrl"])
def test_checkpoint_round_trip_and_exact_resume(method, sim_snapshot_path, text_encoder, tmp_path):
    train, Cfg = (train_lcbc, LCBCConfig) if method == "lcbc" else (train_lcrl, LCRLConfig)
    small = _small(Cfg)
    full = train(Cfg(str(sim_snapshot_path), str(tmp_path / "full"), steps=8, **small, **FAST),
                 text_encoder=text_encoder, keep_model=True)
    part = train(Cfg(str(sim_snapshot_path), str(tmp_path / "part"), steps=4, **small, **FAST),
                 text_encoder=text_encoder)
    assert part["step"] == 4
    resumed = train(Cfg(str(sim_snapshot_path), str(tmp_path / "part"), steps=8, **small, **FAST), resume=True,
                    text_encoder=text_encoder)
    assert resumed["step"] == 8

    a = load_file(tmp_path / "full" / "last" / "model.safetensors")
    b = load_file(tmp_path / "part" / "last" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit-identical after resume
    sa = torch.load(tmp_path / "full" / "last" / "train_state.pt", weights_only=True)
    sb = torch.load(tmp_path / "part" / "last" / "train_state.pt", weights_only=True)
    if method == "lcrl":
        assert all(torch.equal(sa["extra"]["target"][k], sb["extra"]["target"][k]) for k in sa["extra"]["target"])
    strip = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]  # noqa: E731
    assert strip(_rows(tmp_path / "full" / "metrics.csv")) == strip(_rows(tmp_path / "part" / "metrics.csv"))
    assert full["val"] == pytest.approx(resumed["val"])

    # round trip: the reloaded policy acts exactly as the model that was trained in memory
    pol = load_policy(tmp_path / "full", text_encoder=text_encoder, which="last")
    assert pol.method == method and pol.config["step"] == 8
    assert pol.config["snapshot"]["content_hash"] == Snapshot(sim_snapshot_path).content_hash
    best = load_policy(tmp_path / "full", text_encoder=text_encoder)  # best/: the lower validation loss of 4 and 8
    assert best.config["step"] == full["best"]["step"] in (4, 8)
    mem = type(pol)(full["model"], pol.config, pol.path, text_encoder=text_encoder)
    s0, s = _frames(sim_snapshot_path, [0, 5, 9], 7)
    emb = pol.encode(["open drawer", "turn faucet left", "move black mug right"])
    np.testing.assert_array_equal(pol.act(s0, s, emb), mem.act(s0, s, emb))
    # ... and differs from the untrained network (the weights really came from training)
    init = train(Cfg(str(sim_snapshot_path), str(tmp_path / "init"), steps=0, **small, **FAST),
                 text_encoder=text_encoder)
    assert init["step"] == 0
    assert not np.array_equal(load_policy(tmp_path / "init", text_encoder=text_encoder).act(s0, s, emb),
                              pol.act(s0, s, emb))

    # an existing checkpoint is never overwritten silently, and resume refuses changed settings
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(Cfg(str(sim_snapshot_path), str(tmp_path / "full"), steps=8, **small, **FAST), text_encoder=text_encoder)
    with pytest.raises(CheckpointError, match="batch_size"):
        train(Cfg(str(sim_snapshot_path), str(tmp_path / "full"), steps=9, **small, **{**FAST, "batch_size": 8}),
              resume=True, text_encoder=text_encoder)


def test_broken_checkpoints_are_reported(sim_snapshot_path, text_encoder, tmp_path):
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_policy(tmp_path)
    out = tmp_path / "ck"
    train_lcbc(LCBCConfig(str(sim_snapshot_path), str(out), steps=2, **_small(LCBCConfig), **FAST),
               text_encoder=text_encoder)
    cfg = (out / "best" / "config.json").read_text()
    (out / "best" / "config.json").write_text(cfg.replace('"step": 2', '"step": 3'))
    with pytest.raises(CheckpointError, match="incomplete checkpoint write"):
        load_policy(out)
    (out / "best" / "config.json").write_text(cfg.replace('"method": "lcbc"', '"method": "gail"'))
    with pytest.raises(BaselineError, match="unknown baseline method"):
        load_policy(out)
    (out / "best" / "config.json").write_text(cfg.replace('"lorel-checkpoint/2"', '"lorel-checkpoint/9"'))
    with pytest.raises(CheckpointError, match=r"best/config.json: unknown checkpoint format 'lorel-checkpoint/9'"):
        load_policy(out)


# ---- act() ------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def trained(sim_snapshot_path, text_encoder, tmp_path_factory):
    out = {}
    for name, train, Cfg in (("lcbc", train_lcbc, LCBCConfig), ("lcrl", train_lcrl, LCRLConfig)):
        d = tmp_path_factory.mktemp(name)
        train(Cfg(str(sim_snapshot_path), str(d), steps=3, **_small(Cfg), **FAST), text_encoder=text_encoder)
        out[name] = load_policy(d, text_encoder=text_encoder)
    return out


@pytest.mark.parametrize("method", ["lcbc", "lcrl"])
def test_act_shapes_range_and_determinism(method, trained, sim_snapshot_path):
    pol = trained[method]
    s0, s = _frames(sim_snapshot_path, [1, 2, 3, 4], 10)
    emb = pol.encode(["open drawer", "close drawer", "turn faucet right", "open drawer"])
    assert emb.shape == (4, pol.text_dim) and emb.dtype == torch.float32
    a = pol.act(s0, s, emb)
    assert a.shape == (4, 5) and a.dtype == np.float32
    assert np.all(np.abs(a) <= 1.0) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, pol.act(s0, s, emb))  # deterministic
    # one row on its own gets the action it gets inside the batch (no dependence on the other rows)
    np.testing.assert_allclose(pol.act(s0[2:3], s[2:3], emb[2]), a[2:3], atol=1e-6)
    # a (D,) embedding is broadcast over the batch
    np.testing.assert_allclose(pol.act(s0, s, emb[0]), pol.act(s0, s, emb[[0, 0, 0, 0]]), atol=1e-6)
    assert not torch.is_grad_enabled() or all(not p.requires_grad or p.grad is None for p in pol.model.parameters())
    assert not pol.model.training


@pytest.mark.parametrize("method", ["lcbc", "lcrl"])
def test_act_rejects_bad_input(method, trained, sim_snapshot_path):
    pol = trained[method]
    s0, s = _frames(sim_snapshot_path, [1, 2], 10)
    emb = pol.encode(["open drawer", "close drawer"])
    with pytest.raises(BaselineError, match="uint8"):
        pol.act(s0.astype(np.float32), s, emb)
    with pytest.raises(BaselineError, match=r"s must be uint8 \(B, 1, 64, 64, 3\)"):
        pol.act(s0, s[:, 0], emb)
    with pytest.raises(BaselineError, match="text_emb"):
        pol.act(s0, s, emb[:, :10])
    with pytest.raises(BaselineError, match="batch sizes"):
        pol.act(s0[:1], s, emb)
    with pytest.raises(TypeError):
        pol.encode("open drawer")


def test_lcrl_act_takes_the_best_sampled_action(trained, sim_snapshot_path):
    pol = trained["lcrl"]
    s0, s = _frames(sim_snapshot_path, [1, 2, 3], 4)
    emb = pol.encode(["open drawer", "close drawer", "move white mug down"])
    pol.refine = False
    try:
        a = pol.act(s0, s, emb)
        # the same samples act() drew (seeded), scored directly: act() returned the argmax of them
        g = torch.Generator().manual_seed(pol.seed)
        samples = (torch.rand(pol.samples, 5, generator=g) * 2 - 1).numpy()
        q = pol.q_values(s0, s, emb, np.broadcast_to(samples, (3, *samples.shape)))
        np.testing.assert_allclose(a, samples[q.argmax(1)], atol=1e-6)
    finally:
        pol.refine = True
    # the refit can only improve on (or keep) the best first-round sample
    a_ref = pol.act(s0, s, emb)
    q_ref = pol.q_values(s0, s, emb, a_ref[:, None])[:, 0]
    assert np.all(q_ref >= q.max(1) - 1e-6)


# ---- LCRL's targets and relabelling -----------------------------------------------------------------------------

class TinyQ(torch.nn.Module):
    """Q logit = w . a + c(state): linear in the action, so the sampled max is easy to check."""

    action_dim = 5

    def __init__(self):
        super().__init__()
        self.w = torch.tensor([2.0, -1.0, 0.5, 0.0, 1.5])

    def features(self, s0, s, text):
        return s.mean(dim=(1, 2, 3, 4)).unsqueeze(1) + text[:, :1]

    def q_logits(self, feats, actions):
        return actions @ self.w + feats


def test_td_target_uses_max_over_sampled_actions():
    q = TinyQ()
    g = torch.Generator().manual_seed(0)
    b = 6
    s0, s1 = torch.rand(b, 1, 3, 8, 8, generator=g), torch.rand(b, 1, 3, 8, 8, generator=g)
    text = torch.randn(b, 4, generator=g)
    reward = torch.tensor([1.0, 0, 0, 0, 1, 0])
    done = torch.tensor([1.0, 1, 0, 0, 0, 0])
    target, actions = td_targets(q, s0, s1, text, reward, done, 0.9, 32, torch.Generator().manual_seed(1))
    assert actions.shape == (b, 32, 5) and actions.abs().max() <= 1
    c = q.features(s0, s1, text)  # (B, 1)
    values = torch.sigmoid(actions @ q.w + c)  # (B, 32)
    expect = reward + 0.9 * (1 - done) * values.max(1).values
    torch.testing.assert_close(target, expect)
    assert torch.equal(target[:2], reward[:2])  # terminal: the reward alone
    assert torch.all(target[2:] > reward[2:] + 0.9 * values[2:].mean(1))  # a max, not a mean
    # with many samples the max approaches the true sup over the box: sigmoid(|w|_1 + c)
    big, _ = td_targets(q, s0, s1, text, torch.zeros(b), torch.zeros(b), 1.0 - 1e-9, 20000,
                        torch.Generator().manual_seed(2))
    sup = torch.sigmoid(q.w.abs().sum() + c[:, 0])
    assert torch.all(big <= sup + 1e-6) and torch.all(big > sup - 0.02)


def test_lcrl_relabelling_and_rewards(sim_snapshot_path, text_encoder):
    snap = Snapshot(sim_snapshot_path)
    cfg = LCRLConfig(str(sim_snapshot_path), "unused", batch_size=256, neg_fraction=0.5, terminal_fraction=0.25)
    data = LabelledTransitions(snap, cfg, text_encoder)
    algo = LCRL(cfg, data, torch.device("cpu"))
    s = algo.sample(torch.Generator().manual_seed(3))
    last = data.steps_per_episode - 1
    assert (s["t"] == last).mean() >= 0.25 and set(s["rows"]) <= set(data.train_rows)
    assert 0.35 < s["neg"].mean() < 0.65
    for r, text, neg in zip(s["rows"], s["text"], s["neg"]):
        own = data.ep_texts[int(data.row_ep[r])]
        assert (int(text) not in own) if neg else (int(text) == data.row_text[r])


# ---- data and bad input -----------------------------------------------------------------------------------------

def test_split_and_flagged_labels(sim_snapshot_path, text_encoder):
    snap = Snapshot(sim_snapshot_path)
    flagged = [r for r in snap.labels if r["did_nothing"]]
    assert flagged and all(r["source"] == "procedural" for r in flagged)  # simulated "do nothing" episodes
    # in simulation "do nothing" episodes are kept by default (auto), as the original does
    data = LabelledTransitions(snap, LCBCConfig(str(sim_snapshot_path), "unused"), text_encoder)
    assert "do nothing" in data.texts and len(data.row_ep) == len(snap.labels)
    dropped = LabelledTransitions(snap, LCBCConfig(str(sim_snapshot_path), "unused", filter_do_nothing="on"),
                                  text_encoder)
    assert "do nothing" not in dropped.texts and len(dropped.row_ep) == len(snap.labels) - len(flagged)
    # the split is the shared one over all episodes: disjoint, 10 % validation and 10 % test
    split = split_episodes(len(snap), 0.1, 0.1, 0)
    assert np.array_equal(data.split.val, split.val) and np.array_equal(data.split.test, split.test)
    assert len(split.val) == len(split.test) == 5 and len(split.train) == 38
    ep = {k: set(data.row_ep[data.rows[k]]) for k in ("train", "val", "test")}
    assert not ep["train"] & ep["val"] and not ep["train"] & ep["test"] and not ep["val"] & ep["test"]
    assert ep["val"] == set(split.val)
    other = LabelledTransitions(snap, LCBCConfig(str(sim_snapshot_path), "unused", split_seed=1), text_encoder)
    assert not np.array_equal(other.split.val, data.split.val)
    assert torch.equal(data.text_emb, text_encoder.encode(data.texts))


def test_no_usable_labels_is_an_error(no_usable_snapshot_path, text_encoder, tmp_path):
    for train, Cfg in ((train_lcbc, LCBCConfig), (train_lcrl, LCRLConfig)):
        with pytest.raises(BaselineError, match=rf"{no_usable_snapshot_path}: no usable labels"):
            train(Cfg(str(no_usable_snapshot_path), str(tmp_path / "x"), steps=1, **FAST), text_encoder=text_encoder)
    assert not (tmp_path / "x").exists()
    # keeping the flagged rows, LCRL still needs two different instructions for its negatives
    with pytest.raises(BaselineError, match="at least two different instructions"):
        train_lcrl(LCRLConfig(str(no_usable_snapshot_path), str(tmp_path / "y"), steps=1, filter_do_nothing="off",
                              val_fraction=0.0, test_fraction=0.0, **FAST), text_encoder=text_encoder)


def test_cli(sim_snapshot_path, no_usable_snapshot_path, tmp_path, capsys):
    from lorel.cli import main

    out = tmp_path / "cli-lcrl"

    def args(steps, *extra):
        return ["baselines", "train-lcrl", "--snapshot", str(sim_snapshot_path), "--out", str(out), "--steps",
                str(steps), "--log-every", "1", "--eval-every", "2", "--val-samples", "16", "--gamma", "0.8",
                "--no-progress", "--no-act-refine", "--conv-width", "0.25", *extra]

    assert main(args(2)) == 0
    cfg = load_policy(out, which="last").config
    assert cfg["train"]["gamma"] == 0.8 and cfg["train"]["act_refine"] is False and cfg["step"] == 2
    assert main(args(2)) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(args(4, "--resume")) == 0
    assert load_policy(out, which="last").config["step"] == 4
    assert main(["baselines", "train-lcbc", "--snapshot", str(no_usable_snapshot_path), "--out",
                 str(tmp_path / "z"), "--steps", "1", "--no-progress"]) == 2
    assert "no usable labels" in capsys.readouterr().err
    assert main(["baselines", "train-lcbc", "--snapshot", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "z"), "--steps", "1", "--no-progress"]) == 2
    assert "not a snapshot" in capsys.readouterr().err


def test_time_limit_stops_and_saves_each_session(sim_snapshot_path, text_encoder, tmp_path):
    cfg = LCBCConfig(str(sim_snapshot_path), str(tmp_path / "t"), steps=5, max_minutes=1e-6, **_small(LCBCConfig),
                     **FAST)
    first = train_lcbc(cfg, text_encoder=text_encoder)
    assert first["stopped_early"] and first["step"] == 1
    assert load_policy(tmp_path / "t", text_encoder=text_encoder).config["step"] == 1
    # the limit is per session: a resumed run gets its own time, not what is left of the first one's
    again = train_lcbc(cfg, resume=True, text_encoder=text_encoder)
    assert again["stopped_early"] and again["step"] == 2


def test_image_encoder_output_depends_on_the_image(sim_snapshot_path):
    """Guards the initialisation: a deep ReLU stack with too small weights outputs the same vector for every
    image (it did with PyTorch's default init), and the policies then ignore what they see."""
    from lorel.baselines.nets import BCNet, QNet
    from lorel.core.images import to_float_images

    fr = torch.from_numpy(np.array(Snapshot(sim_snapshot_path).frames[:32]))
    s0, s = to_float_images(fr[:, :, 0]), to_float_images(fr[:, :, -1])
    for net in (BCNet(text_dim=8), QNet(text_dim=8)):
        with torch.no_grad():
            z = net.encoder(s0, s)
        spread = z.std(0).mean() / z.norm(dim=1).mean()
        assert spread > 1e-3, spread
