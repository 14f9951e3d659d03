"""Prompt tokenizers for the task language, with or without pi0.5's discretised state in the prompt.

PaliGemma's SentencePiece model cannot be downloaded here, so the policies of `eval` read their
prompts through one of two tokenizers that share pi0.5's prompt formats:

- `SentencePieceTokenizer` (new agents): a SentencePiece model trained on the instructions of every
  LIBERO suite's BDDL files (`stmerge-tokenizer`, shipped as `eval/data/assets/libero_prompts.model`),
  BPE on lower-cased text, with byte fallback, so that no instruction is refused: a word it never saw is spelt in
  smaller pieces or bytes. PaliGemma's tokenizer is a SentencePiece model too.
- `Tokenizer`, word-level (the agents made before it): a fixed vocabulary of the covered tasks' words;
  a word outside it raises ValueError naming it.

openpi's `PaligemmaTokenizer` has two prompt formats:

    discrete_state=False (openpi's pi05_libero, `discrete_state_input=False`: the model never sees the state)
        "<bos> pick up the black bowl ... plate action"
    discrete_state=True (pi0.5's default: the state as text, each entry normalised to [-1, 1], 256 bins)
        "<bos> pick up the black bowl ... plate state s127 s131 ... s255 action"

("action" stands for openpi's start-of-answer "\n" / "Action: "), one token per state entry,
left-aligned, padded to `max_len` with mask False. The ids of the special tokens and the state bins
come first, the text's pieces after them. State entries outside [-1, 1] fall into the end bins, as in
openpi. A prompt longer than `max_len` raises ValueError; nothing is dropped or truncated.

    stmerge-tokenizer --out eval/data/assets/libero_prompts.model   # train the SentencePiece model again
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import hashlib
import pathlib
import re
from collections.abc import Iterable, Sequence

import numpy as np

SPECIAL = ("<pad>", "<bos>", "state", "action")
STATE_BINS = 256
FIXED = (*SPECIAL, *(f"s{i}" for i in range(STATE_BINS)))
BOS, STATE, ACTION = (FIXED.index(t) for t in ("<bos>", "state", "action"))
_WORD = re.compile(r"[a-z0-9]+")
SENTENCEPIECE_MODEL = pathlib.Path(__file__).resolve().parent / "assets" / "libero_prompts.model"
SENTENCEPIECE_VOCAB = 512  # pieces, of which 256 are the byte fallback's and 1 is <unk>


def words(text: str) -> list[str]:
    """Lower-case words of `text`; punctuation separates words and is not a token."""
    if not isinstance(text, str):
        raise ValueError(f"a prompt must be a str, got {type(text).__name__}")
    return _WORD.findall(text.lower())


def normalize(text: str) -> str:
    """A prompt as the SentencePiece model reads it: lower case, underscores and line breaks as spaces (as
    openpi cleans its prompts), runs of spaces as one."""
    if not isinstance(text, str):
        raise ValueError(f"a prompt must be a str, got {type(text).__name__}")
    return " ".join(text.lower().replace("_", " ").split())


class _PromptFormat:
    """pi0.5's prompt around a text's token ids: subclasses give `max_len`, `discrete_state`, `vocab` and
    `text_ids(text)` (ids after the fixed tokens)."""

    max_len: int
    discrete_state: bool

    def _check_sizes(self):
        if isinstance(self.max_len, bool) or not isinstance(self.max_len, int) or self.max_len < 1:
            raise ValueError(f"max_len must be an int >= 1, got {self.max_len!r}")
        if not isinstance(self.discrete_state, bool):
            raise ValueError(f"discrete_state must be a bool, got {self.discrete_state!r}")

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def ids(self, prompt: str, state: np.ndarray) -> list[int]:
        """The prompt's token ids: <bos>, its text, ('state', one bin per state entry,) 'action'."""
        state = np.asarray(state, np.float64)
        if state.ndim != 1 or not np.isfinite(state).all():
            raise ValueError(f"state must be a finite 1-D vector, got shape {state.shape}")
        text = self.text_ids(prompt)
        if not self.discrete_state:
            return [BOS, *text, ACTION]
        bins = np.digitize(state, np.linspace(-1, 1, STATE_BINS + 1)[:-1]) - 1  # openpi's binning
        return [BOS, *text, STATE, *(len(SPECIAL) + int(b) for b in np.clip(bins, 0, STATE_BINS - 1)), ACTION]

    def encode(self, prompts: Sequence[str], states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prompts (B strings) and normalised states [B, S] -> token ids int32 [B, max_len], mask bool [B, max_len]."""
        states = np.asarray(states)
        if isinstance(prompts, str) or len(prompts) != len(states):
            raise ValueError(f"expected a sequence of {len(states)} prompts (one per state), got {prompts!r}")
        ids = np.zeros((len(prompts), self.max_len), np.int32)
        mask = np.zeros((len(prompts), self.max_len), bool)
        for i, (prompt, state) in enumerate(zip(prompts, states)):
            toks = self.ids(prompt, state)
            if len(toks) > self.max_len:
                raise ValueError(f"prompt {prompt!r} with a {len(state)}-entry state needs {len(toks)} tokens, "
                                 f"more than max_len={self.max_len}")
            ids[i, :len(toks)] = toks
            mask[i, :len(toks)] = True
        return ids, mask

    def decode(self, ids: np.ndarray, mask: np.ndarray) -> str:
        """The tokens of one encoded prompt, space-separated (for inspection)."""
        vocab = self.vocab
        return " ".join(vocab[i] for i, m in zip(np.asarray(ids), np.asarray(mask)) if m)


@dataclasses.dataclass(frozen=True)
class Tokenizer(_PromptFormat):
    """Word-level: the fixed tokens, then the task words (sorted); a word outside them is refused.
    discrete_state: whether prompts carry the state bins (the vocabulary is the same either way)."""

    task_words: tuple[str, ...]
    max_len: int
    discrete_state: bool = False

    def __post_init__(self):
        object.__setattr__(self, "task_words", tuple(self.task_words))
        self._check_sizes()
        clash = set(self.task_words) & set(FIXED)
        if clash or len(set(self.task_words)) != len(self.task_words) or not all(
                _WORD.fullmatch(w) for w in self.task_words):
            raise ValueError(f"task_words must be distinct lower-case words, none of {SPECIAL} or a state bin; "
                             f"got {self.task_words!r}")

    @classmethod
    def from_texts(cls, texts: Iterable[str], max_len: int, discrete_state: bool = False) -> Tokenizer:
        """The vocabulary of every word in `texts`."""
        return cls(tuple(sorted({w for t in texts for w in words(t)})), max_len, discrete_state)

    @property
    def vocab(self) -> tuple[str, ...]:
        return (*FIXED, *self.task_words)

    @functools.cached_property
    def _ids(self) -> dict[str, int]:
        return {w: i for i, w in enumerate(self.vocab)}

    def unknown_words(self, prompt: str) -> list[str]:
        """The words of `prompt` outside the vocabulary (empty if it can be encoded)."""
        return [w for w in words(prompt) if w not in self._ids]

    def text_ids(self, prompt: str) -> list[int]:
        unknown = self.unknown_words(prompt)
        if unknown:
            raise ValueError(f"words {unknown} of prompt {prompt!r} are not in the vocabulary "
                             f"({len(self.task_words)} task words)")
        return [self._ids[w] for w in words(prompt)]

    def to_dict(self) -> dict:
        return {"task_words": list(self.task_words), "max_len": self.max_len, "discrete_state": self.discrete_state}


@dataclasses.dataclass(frozen=True)
class SentencePieceTokenizer(_PromptFormat):
    """A SentencePiece model (its serialised bytes) after the fixed tokens; reads any text."""

    model: bytes
    max_len: int
    discrete_state: bool = False

    def __post_init__(self):
        self._check_sizes()
        if not isinstance(self.model, bytes) or not self.model:
            raise ValueError("model must be the non-empty bytes of a SentencePiece model")
        self._processor  # a model that does not load fails here, not at the first prompt

    @classmethod
    def load(cls, max_len: int, discrete_state: bool = False,
             path: str | pathlib.Path = SENTENCEPIECE_MODEL) -> SentencePieceTokenizer:
        """The tokenizer of a SentencePiece model file (default: the shipped LIBERO model)."""
        path = pathlib.Path(path)
        if not path.is_file():
            raise ValueError(f"no SentencePiece model at {path}; make one with `stmerge-tokenizer --out {path}`")
        return cls(path.read_bytes(), max_len, discrete_state)

    @functools.cached_property
    def _processor(self):
        import sentencepiece  # only agents that use it need it

        try:
            return sentencepiece.SentencePieceProcessor(model_proto=self.model)
        except RuntimeError as e:
            raise ValueError(f"model is not a SentencePiece model: {e}") from None

    @functools.cached_property
    def vocab(self) -> tuple[str, ...]:
        sp = self._processor
        return (*FIXED, *(sp.id_to_piece(i) for i in range(sp.get_piece_size())))

    def unknown_words(self, prompt: str) -> list[str]:
        """Always empty: byte fallback spells any word."""
        normalize(prompt)  # still only a str is a prompt
        return []

    def text_ids(self, prompt: str) -> list[int]:
        return [len(FIXED) + i for i in self._processor.encode(normalize(prompt), out_type=int)]

    def pieces(self, prompt: str) -> list[str]:
        """The text's pieces (for inspection)."""
        return [self.vocab[i] for i in self.text_ids(prompt)]

    def to_dict(self) -> dict:
        return {"kind": "sentencepiece", "model_base64": base64.b64encode(self.model).decode(),
                "model_sha256": hashlib.sha256(self.model).hexdigest(), "max_len": self.max_len,
                "discrete_state": self.discrete_state}


def tokenizer_from_dict(data: dict) -> Tokenizer | SentencePieceTokenizer:
    """A tokenizer as `to_dict` wrote it (an agent's agent.json)."""
    if isinstance(data, dict) and data.get("kind") == "sentencepiece":
        keys = {"kind", "model_base64", "model_sha256", "max_len", "discrete_state"}
        if set(data) != keys:
            raise ValueError(f"not a SentencePiece tokenizer dict (keys {sorted(keys)}): {sorted(data)}")
        model = base64.b64decode(data["model_base64"])
        if hashlib.sha256(model).hexdigest() != data["model_sha256"]:
            raise ValueError("the SentencePiece model's bytes do not match their SHA-256: the file is corrupt")
        return SentencePieceTokenizer(model, data["max_len"], data["discrete_state"])
    if not isinstance(data, dict) or set(data) != {"task_words", "max_len", "discrete_state"}:
        raise ValueError(f"not a tokenizer dict (keys task_words, max_len, discrete_state; or kind "
                         f"'sentencepiece'): {data!r}")
    return Tokenizer(tuple(data["task_words"]), data["max_len"], data["discrete_state"])


def instructions() -> list[str]:
    """The distinct instructions of every LIBERO suite's BDDL files, sorted."""
    from stmerge_eval.sim import bddl

    return sorted({task.language for suite in sorted(p.name for p in bddl.bddl_root().iterdir() if p.is_dir())
                   for task in bddl.load_suite(suite)})


def train_sentencepiece(texts: Sequence[str], out: str | pathlib.Path, vocab_size: int = SENTENCEPIECE_VOCAB) -> bytes:
    """Train a BPE SentencePiece model with byte fallback on `texts` (normalised as prompts are); write it to `out`
    (atomically) and return its bytes. One thread: the same texts give the same model."""
    import sentencepiece

    from stmerge_eval.files import atomic_write

    texts = [normalize(t) for t in texts]
    if not texts or not all(texts):
        raise ValueError("texts must be a non-empty list of non-empty strings")
    model = _Writer()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(texts), model_writer=model, vocab_size=vocab_size, model_type="bpe",
        byte_fallback=True, normalization_rule_name="identity", character_coverage=1.0,
        hard_vocab_limit=False, bos_id=-1, eos_id=-1, pad_id=-1, unk_id=0, num_threads=1,
        minloglevel=2)
    atomic_write(pathlib.Path(out), model.data)
    return model.data


class _Writer:
    """SentencePiece's model_writer: keeps the serialised model."""

    data = b""

    def write(self, data: bytes) -> None:
        self.data = data
