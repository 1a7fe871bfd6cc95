"""Label one piece of a shard (the whole shard, or a pair range of it) in a worker, and time its pairs.

A worker labels a :class:`~labelgen.run.jobs.PieceJob` and hands a :class:`~labelgen.run.jobs.PieceResult`
back: the encoded shard when the piece is the whole shard, its records otherwise, with the motion
state its chain reached. It never writes files; the run's driver does (labelgen.run.output). A
shard's start_pose is set here only where the worker knows it (labelgen.run.start_poses.start_pose).
"""

from __future__ import annotations

import time

from labelgen.config import RunConfig
from labelgen.pipeline import PairResult, accepted_motion, label_sequence
from labelgen.readers import open_sequence
from labelgen.run.jobs import PieceJob, PieceResult
from labelgen.run.records import against_truth, shard_info, shard_stats, to_record
from labelgen.run.start_poses import start_pose
from labelgen.shards import encode_shard, pre_encode


def label_piece(piece: PieceJob, cfg: RunConfig, tick=None) -> PieceResult:
    """Label the piece's pairs (after its warm-up); tick() after each record. A whole shard is encoded."""
    job = piece.shard
    reader = open_sequence(job.dataset, job.root, job.sequence, **job.reader_options, colour=cfg.colour)
    start = piece.first - 1 - piece.warmup
    state, start_state, records, truth, (pose, source) = piece.previous_T, None, [], [], (None, None)
    state_before_last, seconds = None, []
    pairs = label_sequence(reader, cfg.labels, start, piece.last + 1, previous_T=state, labels_from=piece.first)
    for prev, cur, res in pairs:
        if cur.index == piece.first:
            start_state = state
            if piece.first == job.first:  # only the shard's first piece gives the shard's metadata
                pose, source = start_pose(reader, prev)
        if cur.index == piece.last:
            state_before_last = state
        state = accepted_motion(state, res)
        if cur.index < piece.first:  # a warm-up pair
            continue
        began = time.perf_counter()
        # the pair before's resized image_cur is this pair's image_prev (records follow each other)
        image_prev = records[-1].image_cur if records and records[-1].index_cur == prev.index else None
        record = to_record(prev, cur, res, cfg, image_prev)
        records.append(record)
        truth.append(against_truth(reader, record, res))
        seconds.append(pair_seconds(res, time.perf_counter() - began))
        if tick is not None and not piece.redo:  # a redone piece's pairs were counted the first time
            tick()
    info = shard_info(reader, cfg, piece.first, piece.last, len(records), pose, source)
    result = PieceResult(piece, start_state, info, records, truth, steps=[r.T_prev_cur for r in records])
    result.end_state, result.state_before_last = state, state_before_last
    began = time.perf_counter()
    if piece.whole_shard:
        result.payload, result.stats = encode_shard(records, info, cfg.format, cfg.image_codec), shard_stats(result)
        result.records, result.truth = [], []
    else:
        result.chunks = pre_encode(records, info, cfg.format, cfg.image_codec, job.first)
    result.seconds = share_out(seconds, "shard", time.perf_counter() - began)
    return result


# The stages of a pair as the labelling summary names them, in pipeline order (labelgen.report.table)
STAGES = ("read", "disparity", "depth + cloud", "tracking + PnP", "ICP + gate", "flow", "record", "shard")


def pair_seconds(res: PairResult, record: float) -> dict[str, float]:
    """The seconds of each of STAGES but 'shard' for one labelled pair: the pipeline's steps
    (PairResult.seconds), its registration split into the initial guess and ICP with the gate's scoring
    (RegistrationResult.seconds), and record: making the pair's shard record (and scoring it against
    synthetic truth where there is some)."""
    steps = res.seconds
    icp = min(res.registration.seconds, steps["registration"])
    return {
        "read": steps["read"],
        "disparity": steps["disparity"],
        "depth + cloud": steps["depth"],
        "tracking + PnP": steps["registration"] - icp,
        "ICP + gate": icp,
        "flow": steps["flow"],
        "record": record,
    }


def share_out(seconds: list[dict[str, float]], stage: str, total: float) -> list[dict[str, float]]:
    """seconds (one dict per record) with an equal share of total added to each record's stage: time
    spent on the records together (encoding a shard or a piece of it, writing it)."""
    share = total / max(len(seconds), 1)
    return [s | {stage: s.get(stage, 0.0) + share} for s in seconds]
