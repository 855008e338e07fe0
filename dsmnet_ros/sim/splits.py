"""Disjoint object seeds for training and evaluation.

The model trains only on objects built with TRAIN_SEEDS; the benchmark and the evaluation use
only EVAL_SEEDS, so no evaluated object instance was ever seen in training.
"""
from __future__ import annotations

from collections.abc import Iterable

TRAIN_SEEDS: range = range(0, 1000)
EVAL_SEEDS: range = range(10_000, 11_000)


def split_of(seeds: Iterable[int]) -> str:
    """'train', 'eval', 'mixed' (both) or 'other' (neither) for a collection of object seeds."""
    seeds = list(seeds)
    in_train = any(s in TRAIN_SEEDS for s in seeds)
    in_eval = any(s in EVAL_SEEDS for s in seeds)
    if in_train and in_eval:
        return "mixed"
    if in_train and all(s in TRAIN_SEEDS for s in seeds):
        return "train"
    if in_eval and all(s in EVAL_SEEDS for s in seeds):
        return "eval"
    return "other" if not (in_train or in_eval) else "mixed"
