"""A tokenizer for instructions, built here from the instruction template and the object catalogue (nothing
downloaded). Words are lower-cased; numbers are split into sign, digits and the decimal point, so angles
such as "-17.0" read as "-", "1", "7", ".", "0". Id 0 pads, id 1 is unknown.
"""

from __future__ import annotations

import functools
import re

import numpy as np

MAX_TOKENS = 64
PAD, UNK = 0, 1
_TOKEN = re.compile(r"[a-z]+|\d|[-.]")


def tokens(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


@functools.lru_cache(maxsize=1)
def vocabulary() -> tuple[str, ...]:
    """The vocabulary: template words, object descriptions, digits; sorted, deterministic."""
    from ttsjax.world import episodes, objects

    words = set(tokens(episodes.INSTRUCTION_TEMPLATE.replace("{", " ").replace("}", " ")))
    words |= set(tokens("left right front back a an the target is"))
    for obj in objects.CATALOGUE.values():
        words |= set(tokens(obj.description))
    words |= set("0123456789") | {"-", "."}
    return ("<pad>", "<unk>") + tuple(sorted(words))


def encode(text: str, length: int = MAX_TOKENS) -> np.ndarray:
    """(length,) int32 token ids, truncated or padded with PAD."""
    index = {w: i for i, w in enumerate(vocabulary())}
    ids = [index.get(t, UNK) for t in tokens(text)][:length]
    return np.array(ids + [PAD] * (length - len(ids)), np.int32)
