"""Text encoder: offline loading, pooling choice, the embedding cache, clear errors, the -PM encoder."""

from __future__ import annotations

import pytest
import torch

from lorel.text import DEFAULT_MODEL, ScratchTextEncoder, TextEncoder, TextEncoderError, bundled_model_dir


def test_default_encoder_shape_and_name(text_encoder):
    e = text_encoder.encode(["open drawer", "close drawer", "open drawer"])
    assert e.shape == (3, text_encoder.dim) and text_encoder.dim == 384
    assert e.dtype == torch.float32
    assert text_encoder.name == DEFAULT_MODEL
    assert torch.equal(e[0], e[2])
    assert not torch.allclose(e[0], e[1])
    assert text_encoder.encode([]).shape == (0, 384)
    with pytest.raises(TypeError):
        text_encoder.encode("open drawer")


def test_embeddings_match_a_direct_transformer_run(text_encoder):
    """Mean pooling over real tokens, computed independently here."""
    from transformers import AutoModel, AutoTokenizer

    folder = bundled_model_dir()
    tok = AutoTokenizer.from_pretrained(folder, local_files_only=True)
    model = AutoModel.from_pretrained(folder, local_files_only=True).eval()
    texts = ["turn faucet left", "move white mug down and left and open drawer"]
    with torch.no_grad():
        b = tok(texts, padding=True, return_tensors="pt")
        h = model(**b).last_hidden_state
    for i, t in enumerate(texts):
        n = int(b["attention_mask"][i].sum())
        ref = h[i, :n].mean(0)
        assert torch.allclose(text_encoder.encode([t])[0], ref, atol=1e-5)


def test_disk_cache_skips_the_model(text_cache_dir, text_encoder):
    texts = ["move black mug right", "shut the cabinet"]
    first = text_encoder.encode(texts)
    fresh = TextEncoder(cache_dir=text_cache_dir)
    again = fresh.encode(texts)
    assert fresh.encoded_count == 0 and fresh._model is None  # served from disk, transformer never loaded
    assert torch.equal(first, again)
    # Only unseen strings reach the transformer.
    fresh.encode(texts + ["spin nozzle left"])
    assert fresh.encoded_count == 1


def test_a_vector_does_not_depend_on_what_the_cache_held(tmp_path):
    """A reward's text table is encoded where some strings may be cached already (a warm machine) or none (a
    fresh one): each string's vector must be the same to the bit either way, or the training does not repeat.
    In a padded batch a string's low bits differ between padded and unpadded (the batch's longest), so a cache
    holding the longest strings changed the vectors of the next ones."""
    texts = ["open drawer", "close the drawer and turn faucet left", "move white mug down and right",
             "turn faucet right", "push the black mug to the right and open the drawer", "do nothing",
             "move black mug right", "slide the white cup toward the front and close the drawer"]
    cold = TextEncoder(cache_dir=tmp_path / "cold").encode(texts)
    warm = TextEncoder(cache_dir=tmp_path / "warm")
    warm.encode([texts[-1], texts[4]])  # the two longest strings are cached before the rest
    assert torch.equal(warm.encode(texts), cold)
    assert warm.encoded_count == len(texts)
    alone_reversed = TextEncoder(disk_cache=False).encode_uncached(texts[::-1])
    assert torch.equal(alone_reversed.flip(0), cold)
    padded = TextEncoder(disk_cache=False).encode_uncached(texts, batched=True)  # the per-batch path: close
    assert torch.allclose(padded, cold, atol=1e-5)


def test_cache_is_keyed_by_model_and_pooling(text_cache_dir, text_encoder):
    cls = TextEncoder(pooling="cls", cache_dir=text_cache_dir)
    assert cls.key != text_encoder.key
    a, b = text_encoder.encode(["open drawer"]), cls.encode(["open drawer"])
    assert cls.encoded_count == 1
    assert not torch.allclose(a, b)


def test_local_path_selects_the_model(text_cache_dir):
    enc = TextEncoder(str(bundled_model_dir()), cache_dir=text_cache_dir, disk_cache=False)
    assert enc.name == str(bundled_model_dir())
    assert enc.dim == 384


def test_missing_model_is_a_clear_error_not_a_download(tmp_path):
    # A hub name that is in no local cache: the error says so instead of trying the network.
    with pytest.raises(TextEncoderError, match="'lorel-tests/no-such-encoder' is not available offline.*never"):
        TextEncoder("lorel-tests/no-such-encoder", cache_dir=tmp_path)
    with pytest.raises(TextEncoderError, match="does not exist"):
        TextEncoder(str(tmp_path / "no-such-model"), cache_dir=tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TextEncoderError, match="no config.json"):
        TextEncoder(str(tmp_path / "empty"), cache_dir=tmp_path)
    with pytest.raises(TextEncoderError, match="unknown pooling"):
        TextEncoder(pooling="max", cache_dir=tmp_path)


def test_scratch_encoder_vocab_unknown_words_and_gradients():
    enc = ScratchTextEncoder.from_instructions(["open drawer", "move white mug down and left"], dim=16)
    assert enc.vocab == sorted(["open", "drawer", "move", "white", "mug", "down", "and", "left"])
    ids, lengths = enc.token_ids(["open drawer", "shut cabinet now"])
    assert lengths.tolist() == [2, 3]
    assert ids[1, :3].tolist() == [enc.UNK] * 3
    out = enc.encode(["open drawer", "move white mug left and down"])
    assert out.shape == (2, 16)
    out.sum().backward()
    assert enc.embed.weight.grad is not None and enc.embed.weight.grad.abs().sum() > 0
    # Word order matters (a bag of words could not tell these apart).
    a = enc.encode(["move white mug down and left"])
    b = enc.encode(["move white mug left and down"])
    assert not torch.allclose(a, b)
