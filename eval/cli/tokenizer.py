"""Train the prompts' SentencePiece model on the instructions of every LIBERO suite's BDDL files.

    stmerge-tokenizer                       # writes the shipped eval/data/assets/libero_prompts.model again
    stmerge-tokenizer --out runs/prompts.model --vocab-size 1024
"""

from __future__ import annotations

import argparse
import pathlib

from stmerge_eval.data.tokenizer import (
    FIXED,
    SENTENCEPIECE_MODEL,
    SENTENCEPIECE_VOCAB,
    SentencePieceTokenizer,
    instructions,
    train_sentencepiece,
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="stmerge-tokenizer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=SENTENCEPIECE_MODEL,
                        help="model file to write (default: the shipped eval/data/assets/libero_prompts.model)")
    parser.add_argument("--vocab-size", type=int, default=SENTENCEPIECE_VOCAB,
                        help=f"pieces, 256 of them bytes (default {SENTENCEPIECE_VOCAB})")
    args = parser.parse_args(argv)
    if args.vocab_size <= 257:
        raise SystemExit(f"--vocab-size must exceed the 256 byte pieces and <unk>, got {args.vocab_size}")
    texts = instructions()
    data = train_sentencepiece(texts, args.out, args.vocab_size)
    tok = SentencePieceTokenizer(data, max_len=10**6)
    longest = max(texts, key=lambda t: len(tok.text_ids(t)))
    print(f"{args.out}: {len(data)} bytes, {tok.vocab_size - len(FIXED)} pieces, trained on {len(texts)} "
          f"instructions; the longest takes {len(tok.text_ids(longest))} pieces: {longest!r}")


if __name__ == "__main__":
    main()
