"""stmerge_eval.data.tokenizer: words and SentencePiece, pi0.5's state bins, padding, clear errors, round trip."""

import json

import numpy as np
import pytest

from stmerge_eval.data.tokenizer import (
    SENTENCEPIECE_MODEL,
    SENTENCEPIECE_VOCAB,
    STATE_BINS,
    SentencePieceTokenizer,
    Tokenizer,
    instructions,
    tokenizer_from_dict,
    train_sentencepiece,
    words,
)


def test_encode_decode_and_state_bins():
    texts = ["Pick up the bowl, place it.", "put the bowl on the plate"]
    tok = Tokenizer.from_texts(texts, max_len=16, discrete_state=True)
    assert tok.task_words == ("bowl", "it", "on", "pick", "place", "plate", "put", "the", "up")
    assert tok.vocab_size == 4 + STATE_BINS + 9
    ids, mask = tok.encode(["put the bowl on the plate"], np.array([[-1.0, 0.0, 1.0, -5.0, 0.999]]))
    assert ids.shape == mask.shape == (1, 16) and ids.dtype == np.int32 and mask.dtype == bool
    assert mask.sum() == 1 + 6 + 1 + 5 + 1 and not mask[0, 14:].any() and (ids[0, ~mask[0]] == 0).all()
    # openpi's binning of [-1, 1] into 256: -1 -> 0, 0 -> 128, 1 and above -> 255, below -1 -> 0
    assert tok.decode(ids[0], mask[0]) == "<bos> put the bowl on the plate state s0 s128 s255 s0 s255 action"
    assert tokenizer_from_dict(tok.to_dict()) == tok


def test_pi05_libero_prompts_leave_the_state_out():
    tok = Tokenizer.from_texts(["put the bowl on the plate"], max_len=9)  # the default, as openpi's pi05_libero
    assert not tok.discrete_state and tok.vocab == Tokenizer(tok.task_words, 9, discrete_state=True).vocab
    ids, mask = tok.encode(["put the bowl on the plate"] * 2, np.array([[-1.0, 0.5], [1.0, 0.2]]))
    assert tok.decode(ids[0], mask[0]) == "<bos> put the bowl on the plate action"
    np.testing.assert_array_equal(ids[0], ids[1])  # the state changes nothing
    assert tokenizer_from_dict(tok.to_dict()) == tok
    with pytest.raises(ValueError, match="finite 1-D"):  # but it is still checked
        tok.encode(["put the bowl"], np.array([[np.nan]]))


def test_errors_name_the_problem():
    tok = Tokenizer.from_texts(["put the bowl on the plate"], max_len=12, discrete_state=True)
    with pytest.raises(ValueError, match=r"words \['cup'\] of prompt 'put the cup on the plate' are not in"):
        tok.encode(["put the cup on the plate"], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="needs 14 tokens, more than max_len=12"):
        tok.encode(["put the bowl on the plate"], np.zeros((1, 5)))
    with pytest.raises(ValueError, match="finite 1-D"):
        tok.encode(["put the bowl"], np.array([[np.nan]]))
    with pytest.raises(ValueError, match="one per state"):
        tok.encode("put the bowl", np.zeros((1, 2)))
    with pytest.raises(ValueError, match="distinct lower-case words"):
        Tokenizer(("state",), 8)
    with pytest.raises(ValueError, match="max_len must be an int >= 1"):
        Tokenizer(("a",), 0)
    with pytest.raises(ValueError, match="discrete_state must be a bool, got 1"):
        Tokenizer(("a",), 8, 1)
    with pytest.raises(ValueError, match="not a tokenizer dict"):
        tokenizer_from_dict({"words": []})
    assert words("Put the BOWL, on-top.") == ["put", "the", "bowl", "on", "top"]


def test_sentencepiece_reads_every_libero_instruction_and_any_text():
    tok = SentencePieceTokenizer.load(max_len=32, discrete_state=True)
    texts = instructions()
    assert len(texts) > 100 and tok.vocab_size == 4 + STATE_BINS + SENTENCEPIECE_VOCAB
    ids, mask = tok.encode(texts, np.zeros((len(texts), 8)))  # all of LIBERO's instructions, with an 8-D state
    assert mask.sum(1).max() <= 32 and (ids[mask] < tok.vocab_size).all()
    assert tok.pieces("Put the white mug on the left plate") == ["▁put", "▁the", "▁white", "▁mug", "▁on", "▁the",
                                                                 "▁left", "▁plate"]
    # a word it never saw, punctuation and non-ASCII text are spelt out, never refused
    assert tok.unknown_words("grab the zebra! déjà vu") == []
    assert "<0x7A>" in tok.pieces("zebra") and "<0xC3>" in tok.pieces("déjà")
    ids, mask = tok.encode(["put the bowl on the plate"], np.array([[-1.0, 0.0, 1.0]]))
    assert tok.decode(ids[0], mask[0]) == "<bos> ▁put ▁the ▁bowl ▁on ▁the ▁plate state s0 s128 s255 action"
    # case, underscores and spaces as openpi cleans prompts
    np.testing.assert_array_equal(tok.encode(["PUT  the_bowl"], np.zeros((1, 1)))[0],
                                  tok.encode(["put the bowl"], np.zeros((1, 1)))[0])
    back = tokenizer_from_dict(json.loads(json.dumps(tok.to_dict())))
    assert back == tok and tokenizer_from_dict(Tokenizer(("a",), 8).to_dict()) == Tokenizer(("a",), 8)


def test_sentencepiece_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="needs 35 tokens, more than max_len=32"):
        SentencePieceTokenizer.load(max_len=32, discrete_state=True).encode(["put " * 24], np.zeros((1, 8)))
    with pytest.raises(ValueError, match="not a SentencePiece model"):
        SentencePieceTokenizer(b"garbage", 8)
    with pytest.raises(ValueError, match="no SentencePiece model at"):
        SentencePieceTokenizer.load(8, path=tmp_path / "none.model")
    data = SentencePieceTokenizer.load(8).to_dict()
    with pytest.raises(ValueError, match="do not match their SHA-256"):
        tokenizer_from_dict({**data, "model_sha256": "0" * 64})
    with pytest.raises(ValueError, match="not a SentencePiece tokenizer dict"):
        tokenizer_from_dict({"kind": "sentencepiece"})
    with pytest.raises(ValueError, match="a prompt must be a str"):
        SentencePieceTokenizer.load(8).encode([3], np.zeros((1, 1)))


def test_the_shipped_model_is_what_its_command_makes(tmp_path):
    made = train_sentencepiece(instructions(), tmp_path / "m.model")
    assert (tmp_path / "m.model").read_bytes() == made == SENTENCEPIECE_MODEL.read_bytes()
