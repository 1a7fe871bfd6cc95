"""``trainer eval -j``: the sequences of an evaluation (and the robustness tests' passes over them), each in
a process of its own.

The processes are spawned (not forked: this process has run torch, whose thread pools do not survive a
fork) and run torch on as many threads as this process, so that every sequence gives the numbers it
gives in this process (-j 1). Each process gets its sequence's records and the bound evaluation
function (the model travels pickled); results come back in the order of the sequences.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor

from trainer.metrics import SequenceResult


def _no_tick(n: int) -> None:
    """A worker's progress goes nowhere: the parent counts a sequence when it comes back."""


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def evaluate_sequences(
    evaluate_records: Callable[..., SequenceResult],
    tasks: Sequence[tuple[list, dict]],
    workers: int = 1,
    tick: Callable[[int], None] = lambda n: None,
) -> list[SequenceResult]:
    """evaluate_records(records, **kwargs) for each (records, kwargs) of tasks (a sequence's records and,
    e.g., its perturbations), in up to `workers` processes (1: here, ticking per pair as evaluate_records
    does). tick(len(records)) once a task is back from a process. Results in the order of tasks."""
    if workers <= 1 or len(tasks) <= 1:
        return [evaluate_records(records, **kwargs) for records, kwargs in tasks]
    import torch

    quiet = functools.partial(evaluate_records, tick=_no_tick)
    context = mp.get_context("spawn")
    threads = (torch.get_num_threads(),)
    with ProcessPoolExecutor(min(workers, len(tasks)), context, _set_threads, threads) as pool:
        futures = [pool.submit(quiet, records, **kwargs) for records, kwargs in tasks]
        results = []
        for (records, _), future in zip(tasks, futures, strict=True):
            results.append(future.result())
            tick(len(records))
    return results
