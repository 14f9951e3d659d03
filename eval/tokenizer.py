"""A word-level tokenizer for the task language, with or without pi0.5's discretised state in the prompt.

PaliGemma's SentencePiece model cannot be downloaded here, so the policies of `eval` read their
prompts through this one: a fixed vocabulary of the words of the covered tasks' instructions, plus
the 256 state bins and the few words of pi0.5's prompt formats. openpi's `PaligemmaTokenizer` has two:

    discrete_state=False (openpi's pi05_libero, `discrete_state_input=False`: the model never sees the state)
        "<bos> pick up the black bowl ... plate action"
    discrete_state=True (pi0.5's default: the state as text, each entry normalised to [-1, 1], 256 bins)
        "<bos> pick up the black bowl ... plate state s127 s131 ... s255 action"

("action" stands for openpi's start-of-answer "\n" / "Action: "), one token per word and per
state entry, left-aligned, padded to `max_len` with mask False. State entries outside [-1, 1] fall
into the end bins, as in openpi. A word outside the vocabulary or a prompt longer than `max_len`
raises ValueError naming it; nothing is dropped or truncated.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Iterable, Sequence

import numpy as np

SPECIAL = ("<pad>", "<bos>", "state", "action")
STATE_BINS = 256
_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    """Lower-case words of `text`; punctuation separates words and is not a token."""
    if not isinstance(text, str):
        raise ValueError(f"a prompt must be a str, got {type(text).__name__}")
    return _WORD.findall(text.lower())


@dataclasses.dataclass(frozen=True)
class Tokenizer:
    """A fixed vocabulary: the special tokens, the state bins s0..s255, then the task words (sorted).
    discrete_state: whether prompts carry the state bins (the vocabulary is the same either way)."""

    task_words: tuple[str, ...]
    max_len: int
    discrete_state: bool = False

    def __post_init__(self):
        object.__setattr__(self, "task_words", tuple(self.task_words))
        if isinstance(self.max_len, bool) or not isinstance(self.max_len, int) or self.max_len < 1:
            raise ValueError(f"max_len must be an int >= 1, got {self.max_len!r}")
        if not isinstance(self.discrete_state, bool):
            raise ValueError(f"discrete_state must be a bool, got {self.discrete_state!r}")
        clash = set(self.task_words) & set(self._fixed())
        if clash or len(set(self.task_words)) != len(self.task_words) or not all(
                _WORD.fullmatch(w) for w in self.task_words):
            raise ValueError(f"task_words must be distinct lower-case words, none of {SPECIAL} or a state bin; "
                             f"got {self.task_words!r}")

    @staticmethod
    def _fixed() -> tuple[str, ...]:
        return (*SPECIAL, *(f"s{i}" for i in range(STATE_BINS)))

    @classmethod
    def from_texts(cls, texts: Iterable[str], max_len: int, discrete_state: bool = False) -> Tokenizer:
        """The vocabulary of every word in `texts`."""
        return cls(tuple(sorted({w for t in texts for w in words(t)})), max_len, discrete_state)

    @property
    def vocab(self) -> tuple[str, ...]:
        return (*self._fixed(), *self.task_words)

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    @functools.cached_property
    def _ids(self) -> dict[str, int]:
        return {w: i for i, w in enumerate(self.vocab)}

    def unknown_words(self, prompt: str) -> list[str]:
        """The words of `prompt` outside the vocabulary (empty if it can be encoded)."""
        return [w for w in words(prompt) if w not in self._ids]

    def tokens(self, prompt: str, state: np.ndarray) -> list[str]:
        """The prompt's tokens: <bos>, its words, ('state', one bin per state entry,) 'action'."""
        state = np.asarray(state, np.float64)
        if state.ndim != 1 or not np.isfinite(state).all():
            raise ValueError(f"state must be a finite 1-D vector, got shape {state.shape}")
        if not self.discrete_state:
            return ["<bos>", *words(prompt), "action"]
        bins = np.digitize(state, np.linspace(-1, 1, STATE_BINS + 1)[:-1]) - 1  # openpi's binning
        return ["<bos>", *words(prompt), "state", *(f"s{b}" for b in np.clip(bins, 0, STATE_BINS - 1)), "action"]

    def encode(self, prompts: Sequence[str], states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prompts (B strings) and normalised states [B, S] -> token ids int32 [B, max_len], mask bool [B, max_len]."""
        states = np.asarray(states)
        if isinstance(prompts, str) or len(prompts) != len(states):
            raise ValueError(f"expected a sequence of {len(states)} prompts (one per state), got {prompts!r}")
        ids, vocab = np.zeros((len(prompts), self.max_len), np.int32), self._ids
        mask = np.zeros((len(prompts), self.max_len), bool)
        for i, (prompt, state) in enumerate(zip(prompts, states)):
            toks = self.tokens(prompt, state)
            unknown = self.unknown_words(prompt)
            if unknown:
                raise ValueError(f"words {unknown} of prompt {prompt!r} are not in the vocabulary "
                                 f"({len(self.task_words)} task words)")
            if len(toks) > self.max_len:
                raise ValueError(f"prompt {prompt!r} with a {len(state)}-entry state needs {len(toks)} tokens, "
                                 f"more than max_len={self.max_len}")
            ids[i, :len(toks)] = [vocab[w] for w in toks]
            mask[i, :len(toks)] = True
        return ids, mask

    def decode(self, ids: np.ndarray, mask: np.ndarray) -> str:
        """The tokens of one encoded prompt, space-separated (for inspection)."""
        vocab = self.vocab
        return " ".join(vocab[i] for i, m in zip(np.asarray(ids), np.asarray(mask)) if m)

    def to_dict(self) -> dict:
        return {"task_words": list(self.task_words), "max_len": self.max_len, "discrete_state": self.discrete_state}

    @classmethod
    def from_dict(cls, data: dict) -> Tokenizer:
        if not isinstance(data, dict) or set(data) != {"task_words", "max_len", "discrete_state"}:
            raise ValueError(f"not a tokenizer dict (keys task_words, max_len, discrete_state): {data!r}")
        return cls(tuple(data["task_words"]), data["max_len"], data["discrete_state"])
