"""eval.tokenizer: words, pi0.5's state bins, padding, clear errors, round trip."""

import numpy as np
import pytest

from eval.tokenizer import STATE_BINS, Tokenizer, words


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
    assert Tokenizer.from_dict(tok.to_dict()) == tok


def test_pi05_libero_prompts_leave_the_state_out():
    tok = Tokenizer.from_texts(["put the bowl on the plate"], max_len=9)  # the default, as openpi's pi05_libero
    assert not tok.discrete_state and tok.vocab == Tokenizer(tok.task_words, 9, discrete_state=True).vocab
    ids, mask = tok.encode(["put the bowl on the plate"] * 2, np.array([[-1.0, 0.5], [1.0, 0.2]]))
    assert tok.decode(ids[0], mask[0]) == "<bos> put the bowl on the plate action"
    np.testing.assert_array_equal(ids[0], ids[1])  # the state changes nothing
    assert Tokenizer.from_dict(tok.to_dict()) == tok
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
        Tokenizer.from_dict({"words": []})
    assert words("Put the BOWL, on-top.") == ["put", "the", "bowl", "on", "top"]
