"""Evaluation: run a trained DeepVIO over whole sequences and compare trajectories with the devkit metric.

Per sequence the model sees the pairs in order, one pair per call at batch 1,
as a running VIO would and as the paper runs: the LSTM state and the bias
state S are carried over the whole sequence (``reset_every`` N restarts them
every N pairs, an ablation). VIO-se3 is integrated into a trajectory; so are
the baselines on the same pairs:

  imu-branch         the model's own IMU-se3 (LSTM-IMU fed the status S, which carries vision's
                     feedback: not an IMU-only estimate); VIO models only
  lstm-imu           LSTM-IMU alone: S = 0, no status update, no vision (VIO models only)
  gyro-const-speed   raw gyro strapdown rotation, mean training step along the camera axis
  strapdown          gyro + accelerometer integration from the true initial velocity (trainer.baselines)
  stereo-se3         the chained Stereo-se3 labels (the teacher)
  constant-velocity  every pair moves by the mean training-label motion (stored in the checkpoint)

and the ground truth from the shards' ``gt_T_prev_cur``. Poses are T_world_cam
with the first camera at the origin. ``run_evaluation(...)`` is the library entry
point of ``trainer eval``: every checkpoint on every sequence, the artifacts
written through :mod:`trainer.report`, optionally the Table IV robustness tests.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from labelgen.core import se3 as np_se3
from labelgen.core.geometry import chain
from labelgen.shards import PairLabel, find_shards, iter_records
from trainer import baselines
from trainer.bias import BiasTruth, bias_tracking, find_bias_truth, plot_bias
from trainer.checkpoint import load_model
from trainer.config import from_dict
from trainer.data import DataConfig, pair_arrays
from trainer.errors import DataError
from trainer.eval_pool import evaluate_sequences
from trainer.faults import gyro_change
from trainer.metrics import SequenceResult, metrics_table
from trainer.models import DeepVIO
from trainer.perturb import Perturbation, apply_perturbations, parse_perturbations
from trainer.report import (
    comparisons,
    format_robustness,
    format_table,
    latency_summary,
    plot_sequence,
    write_evo_results,
    write_json,
    write_poses,
)
from trainer.train_log import log_evaluation, training_folder

log = logging.getLogger(__name__)
BASELINES = ("imu-branch", "lstm-imu", "gyro-const-speed", "strapdown", "stereo-se3", "constant-velocity")


def sequence_records(labels: Sequence[str | Path], sequence: str) -> list[PairLabel]:
    """All pairs of one sequence in order, from the label folders; DataError when there are none or gaps.
    Sequences without ground truth (KITTI 11-21, a user's own drive) are returned too (see has_truth)."""
    records = [r for path in find_shards(labels, [sequence]) for r in iter_records(path)]
    records.sort(key=lambda r: r.index_cur)
    if not records:
        raise DataError(f"sequence {sequence}: no label pairs in {', '.join(map(str, labels))}")
    for a, b in zip(records, records[1:], strict=False):
        if b.index_prev != a.index_cur:
            raise DataError(f"sequence {sequence}: pairs {a.index_cur} and {b.index_prev} do not join (missing shard?)")
    return records


def has_truth(records: Sequence[PairLabel]) -> bool:
    """Every pair has its ground-truth relative pose: the sequence gets metrics, not only trajectories."""
    return all(r.gt_T_prev_cur is not None for r in records)


@dataclass
class ModelRun:
    """Per pair (M, 6) float64 [omega, rho]: VIO-se3, the model's IMU-se3 and LSTM-IMU alone (both None
    for VO-F); the per-call latency of the whole model (ms); status: (M, 6) the S each pair was fed."""

    vio: np.ndarray
    imu: np.ndarray | None
    lstm: np.ndarray | None
    latency_ms: list[float]
    status: np.ndarray | None = None


@torch.no_grad()
def run_model(
    model: DeepVIO,
    records: Sequence[PairLabel],
    data: DataConfig,
    device: torch.device,
    reset_every: int = 0,
    tick: Callable[[int], None] = lambda n: None,
) -> ModelRun:
    """Run the model over the pairs in order, state carried (restarted every ``reset_every`` pairs, 0: never);
    tick(1) after each pair."""
    model.eval().to(device)
    cfg, size = model.config, (model.config.width, model.config.height)
    hidden, bias, vio, imu, latency, status = None, None, [], [], [], []
    lstm, lstm_hidden = [], None
    for k, r in enumerate(records):
        if reset_every and k % reset_every == 0:
            hidden, bias, lstm_hidden = None, None, None
        arrays = pair_arrays(r, size, flip=False)
        frames = (torch.from_numpy(arrays["frames"]) - data.mean) / data.std
        readings = torch.from_numpy(arrays["imu"]).to(device)[None, None] if cfg.use_imu else None
        start = time.perf_counter()
        out = model(frames.to(device)[None, None], readings, bias, hidden)
        vio.append(out["vio_se3"][0, 0].double().cpu().numpy())  # the copy to the host waits for the device
        latency.append(1000 * (time.perf_counter() - start))
        if cfg.use_imu:
            imu.append(out["imu_se3"][0, 0].double().cpu().numpy())
            status.append(out["bias"][0, 0].double().cpu().numpy())
            hidden, bias = out["hidden"], out["next_bias"]
            alone, lstm_hidden = model.imu_net(readings[:, 0], readings.new_zeros(1, 6), lstm_hidden)
            lstm.append(alone[0].double().cpu().numpy())
        tick(1)
    if not cfg.use_imu:
        return ModelRun(np.array(vio), None, None, latency)
    return ModelRun(np.array(vio), np.array(imu), np.array(lstm), latency, np.array(status))


def trajectories(
    records: Sequence[PairLabel], run: ModelRun, mean_motion, mean_step: float, pair_seconds: float = 0.0
) -> dict:
    """Chained poses of the model, the baselines and the ground truth: method -> (M + 1, 4, 4); without
    ground truth (has_truth) neither 'gt' nor strapdown, which starts from the true velocity.

    Constant velocity and gyro + constant speed move by their per-pair motion times the pair's duration
    over the training pairs' (pair_seconds; 0: every pair is one nominal interval)."""
    k = baselines.durations(records, pair_seconds)[:, None]  # [M x 1]
    truth = has_truth(records)
    relative = {"gt": np.stack([r.gt_T_prev_cur for r in records])} if truth else {}
    relative |= {
        "deepvio": np_se3.exp(run.vio),
        "stereo-se3": baselines.teacher(records),
        "constant-velocity": np_se3.exp(np.asarray(mean_motion)[None] * k),
    }
    if run.imu is not None:
        relative["imu-branch"] = np_se3.exp(run.imu)
        relative["lstm-imu"] = np_se3.exp(run.lstm)
    if all(r.has_imu and r.T_cam_imu is not None for r in records):
        relative["gyro-const-speed"] = baselines.gyro_constant_speed(records, mean_step, pair_seconds)
        if truth:  # strapdown starts from the true initial velocity
            relative["strapdown"] = baselines.strapdown(records)
    return {name: chain(T) for name, T in relative.items()}


def evaluate_sequence(
    model: DeepVIO,
    records: list[PairLabel],
    data: DataConfig,
    mean_motion: np.ndarray,
    device: torch.device,
    perturbations: Sequence[Perturbation] = (),
    seed: int = 0,
    reset_every: int = 0,
    mean_step: float | None = None,
    pair_seconds: float = 0.0,
    tick: Callable[[int], None] = lambda n: None,
) -> SequenceResult:
    """Perturb (optionally), run the model and integrate every method over one sequence (tick: run_model)."""
    summary, change = "", None
    if perturbations:
        clean = records
        records, applied = apply_perturbations(records, perturbations, seed)
        summary = applied.summary()
        change = gyro_change(clean, records)
        log.info("%s", summary)
    run = run_model(model, records, data, device, reset_every, tick)
    t_ns = np.array([records[0].t_prev_ns] + [r.t_cur_ns for r in records], dtype=np.int64)
    if mean_step is None:  # checkpoints without statistics: the step of the mean motion
        mean_step = float(np.linalg.norm(np_se3.exp(mean_motion)[:3, 3]))
    poses = trajectories(records, run, mean_motion, mean_step, pair_seconds)
    return SequenceResult(records[0].sequence, t_ns, poses, run.latency_ms, summary, change, run.status)


def median_pair_seconds(sequences) -> float:
    """Median pair duration (s) of the clean evaluation records: the nominal interval for checkpoints
    whose statistics predate pair_seconds."""
    return float(np.median([r.seconds for records in sequences for r in records]))


# The paper's Table IV tests (EuRoC MH05 there): 10 deg mis-calibration, 20 ms offset, 90 % IMU and 50 %
# camera frames dropped.
ROBUSTNESS = ("miscalib=10", "imu-offset=20", "imu-drop=0.9", "cam-drop=0.5")


@dataclass(frozen=True)
class Evaluation:
    """What ``trainer eval`` ended with; :meth:`to_dict` is out/metrics.json, ``table_md`` out/table.md.

    out: the output folder. tables: per model, the devkit figures per method (:func:`metrics_table`).
    latency: per model, the per-frame latency summary. plots: the PNG paths written. robustness: per
    model, the Table IV figures (empty unless asked for). perturbation: the perturbation text applied.
    table_md: the markdown table (with the robustness table when there is one). bias: per model and
    sequence, how S tracked the true IMU bias (trainer.bias; only where the truth was found).
    """

    out: Path
    tables: dict[str, dict]
    latency: dict[str, dict]
    plots: list[str]
    robustness: dict[str, dict]
    perturbation: str
    table_md: str
    bias: dict[str, dict] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The summary as written to metrics.json (every field but ``out``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "out"}

    def checks(self, names: Sequence[str]) -> list[tuple[str, str, float, float, bool]]:
        """(model, baseline, model t_rel, baseline t_rel, model better) per model and each baseline of
        names (:func:`trainer.report.comparisons`); ValueError names a baseline the tables lack."""
        return comparisons(self.tables, names)


def run_evaluation(
    checkpoints: Mapping[str, Path],
    labels: Sequence[str],
    sequences: Sequence[str],
    out: Path,
    perturb: str = "",
    robustness: bool = False,
    device: str = "cpu",
    reset_every: int = 0,
    seed: int = 0,
    progress=None,
    truth: Sequence[Path] = (),
    workers: int = 1,
) -> Evaluation:
    """Evaluate each named checkpoint on the sequences and write every artifact (poses, plots,
    out/metrics.json, out/table.md); returns their summary. progress: an object with start(total) and
    update(n) (labelgen.console.Progress), told the pairs the models will run and each pair run. A
    checkpoint in a training folder also gets the metrics and plots in that run's TensorBoard
    (trainer.train_log.log_evaluation). reset_every: restart the LSTM and bias state every N pairs
    (0: never, the online odometry the paper runs). truth: synthetic data roots whose truth/ holds the
    true IMU biases: S is then compared with them (plot and errors after 10 s and 30 s). workers: how
    many sequences of a checkpoint (and of the robustness tests) run at once, each in a process of its
    own (trainer.eval_pool; the same results)."""
    out.mkdir(parents=True, exist_ok=True)
    records = {s: sequence_records(labels, s) for s in sequences}
    measured = [s for s in sequences if has_truth(records[s])]  # the rest get trajectories only
    if len(measured) < len(sequences):
        untrue = ", ".join(s for s in sequences if s not in measured)
        log.info("no ground truth in %s: trajectories and plots only, no metrics", untrue)
    if robustness and not measured:
        raise DataError("the robustness tests compare with the ground truth; no sequence asked for has it")
    perturbations = parse_perturbations(perturb)
    if progress is not None:
        passes = len(checkpoints) * (1 + (len(ROBUSTNESS) + 1 if robustness else 0))
        progress.start(passes * sum(len(r) for r in records.values()))
    torch_device = torch.device(device)
    tables, latency, plots, robust, bias = {}, {}, [], {}, {}
    truths = {s: find_bias_truth(truth, s) for s in sequences}  # read once, for every checkpoint
    tick = progress.update if progress is not None else (lambda n: None)
    for name, path in checkpoints.items():
        model, ckpt = load_model(path)
        data, motion = from_dict(ckpt["train_config"]).data, np.asarray(ckpt["mean_motion"])
        statistics = ckpt.get("statistics", {})
        step = statistics.get("mean_step")
        seconds = statistics.get("pair_seconds") or median_pair_seconds(records.values())
        log.info("%s: state restarted every %s pairs", name, reset_every or "(never)")
        evaluate_records = functools.partial(
            evaluate_sequence,
            model,
            data=data,
            mean_motion=motion,
            device=torch_device,
            seed=seed,
            reset_every=reset_every,
            mean_step=step,
            pair_seconds=seconds,
            tick=tick,
        )
        tasks = [(records[s], {"perturbations": perturbations}) for s in sequences]
        results = evaluate_sequences(evaluate_records, tasks, workers, tick)
        figures = {}
        for result in results:
            write_poses(out / name, result)
            write_evo_results(out / "evo", name, result)
            top, errors = plot_sequence(out / name, result, name)
            plots += [str(p) for p in (top, errors) if p is not None]
            figures[f"{result.sequence}/trajectory"] = top
            if errors is not None:
                figures[f"{result.sequence}/errors"] = errors
            tracked = track_bias(out / name, result, truths[result.sequence], name)
            if tracked is not None:
                bias.setdefault(name, {})[result.sequence] = tracked
                plots.append(tracked["plot"])
        truthful = [r for r in results if "gt" in r.poses]
        tables[name] = metrics_table(truthful) if truthful else {}
        run_folder = training_folder(path)
        if run_folder is not None:  # the run's TensorBoard shows its evaluation beside its curves
            prefix = f"eval[{perturb}]" if perturb else "eval"
            log_evaluation(run_folder, int(ckpt["step"]), tables[name], figures, prefix)
        latency[name] = latency_summary([ms for r in results for ms in r.latency_ms])
        if robustness:
            robust[name] = robustness_table(evaluate_records, records, measured, workers, tick)
    table_md = format_table(tables)
    if len(measured) < len(sequences):
        untrue = ", ".join(s for s in sequences if s not in measured)
        table_md += f"\n\nwithout ground truth (trajectories and plots only, no metrics): {untrue}"
    if robustness:
        table_md += "\n\n" + format_robustness(robust)
    summary = Evaluation(out, tables, latency, plots, robust, perturb, table_md, bias)
    (out / "table.md").write_text(summary.table_md + "\n")
    write_json(out / "metrics.json", summary.to_dict())
    return summary


def track_bias(folder: Path, result: SequenceResult, truth: BiasTruth | None, title: str) -> dict | None:
    """S against the true bias of result's sequence (trainer.bias), plotted to
    folder/<sequence>_bias.png; None for VO-F or without the sequence's truth."""
    if truth is None or result.status is None:
        return None
    tracked = bias_tracking(result.t_ns[:-1], result.status, truth)
    path = plot_bias(folder / f"{result.sequence}_bias.png", tracked, f"sequence {result.sequence}, model {title}: S")
    series = {k: v for k, v in tracked.items() if k != "checks"}
    return {"checks": tracked["checks"], "plot": str(path), "series": series}


def robustness_table(
    evaluate_records, records: Mapping[str, list], sequences: Sequence[str], workers: int = 1, tick=lambda n: None
) -> dict:
    """Per test (clean first): mean-over-sequences t_rel / r_rel of the model, its IMU branch and LSTM-IMU
    alone ('methods'), and how far the test moved the integrated gyro ('gyro_change': gyro_change's
    figures, mean over sequences; None for clean and camera-frame drops). evaluate_records: evaluate_sequence
    with the model and its settings bound; workers, tick: as for trainer.eval_pool.evaluate_sequences."""
    table, tests = {}, [parse_perturbations(spec) for spec in ("",) + ROBUSTNESS]
    tasks = [(records[s], {"perturbations": perturbations}) for perturbations in tests for s in sequences]
    every = evaluate_sequences(evaluate_records, tasks, workers, tick)
    for i, perturbations in enumerate(tests):
        results = every[i * len(sequences) : (i + 1) * len(sequences)]
        methods = metrics_table(results)
        label = perturbations[0].label if perturbations else "clean"
        changes = [r.gyro_change for r in results if r.gyro_change is not None]
        table[label] = {
            "methods": {m: methods[m]["mean"] for m in ("deepvio", "imu-branch", "lstm-imu") if m in methods},
            "gyro_change": {k: float(np.mean([c[k] for c in changes])) for k in changes[0]} if changes else None,
        }
    return table
