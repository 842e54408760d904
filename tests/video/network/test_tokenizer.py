"""CLIP BPE tokenizer: exact open_clip 2.22 ids on the recorded prompts."""

import json

import pytest
import torch

from anymole_core.video.network.tokenizer import EOT_ID, SOT_ID, clean_text, get_tokenizer, tokenize


@pytest.mark.parametrize("prompts,tokens", [
    ("text.prompts", "text.tokens"), ("text_long.prompts", "text_long.tokens"), ("ddim.prompts", "ddim.text_tokens"),
])
def test_tokens_match_open_clip(fx, prompts, tokens):
    texts = json.loads(fx.metadata()[prompts])
    ref = fx.get_tensor(tokens)
    out = tokenize(texts)
    assert out.dtype == torch.int64 and out.shape == ref.shape
    assert torch.equal(out, ref)


def test_truncation_forces_eot():
    out = tokenize(["word " * 200])
    assert out.shape == (1, 77)
    assert out[0, 0] == SOT_ID and out[0, -1] == EOT_ID
    assert (out[0, 1:-1] != 0).all()


def test_empty_and_padding():
    out = tokenize("")
    assert out[0, :2].tolist() == [SOT_ID, EOT_ID] and out[0, 2:].abs().sum() == 0


def test_cleaning_rules():
    # html entities are unescaped twice, whitespace collapsed, lowercased
    assert clean_text("  A&amp;amp;B \n\t C ") == "a&b c"
    assert torch.equal(tokenize("Hello   World"), tokenize("hello world"))


def test_vocab_from_package_data():
    tok = get_tokenizer()
    assert len(tok.encoder) == 49408
    assert tok.encoder["<start_of_text>"] == SOT_ID and tok.encoder["<end_of_text>"] == EOT_ID
