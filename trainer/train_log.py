"""Training logs: a CSV of every logged term and TensorBoard scalars, written by rank 0 only.

Other ranks get the same object with ``enabled=False``: it writes nothing,
so the training loop has no rank checks around logging. TensorBoard also gets
the resolved config (as text, and as hparams with the final metrics, so the
HPARAMS tab sets ablation runs side by side), the model graph once per run,
at each validation a top view of the validation windows' chained VIO-se3
against their labels, and, when ``trainer eval`` runs a checkpoint of a
training folder, the evaluation metrics and trajectory plots
(:func:`log_evaluation`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

from labelgen.console import format_eta

log = logging.getLogger(__name__)


class RunLog:
    """out/config.json once; out/metrics.csv (step, split, name, value rows) and out/tb/ event files."""

    def __init__(self, out: Path, config: dict, enabled: bool = True) -> None:
        self.enabled, self._config = enabled, config
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter

        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        new = not (out / "metrics.csv").exists()
        self._file = open(out / "metrics.csv", "a", newline="")  # noqa: SIM115 (open for the run; appended on resume)
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["step", "split", "name", "value"])
        self._tb = SummaryWriter(str(out / "tb"))
        self._tb.add_text("config", config_markdown(config), 0)

    def write(
        self, step: int, split: str, values: dict[str, float], total: int | None = None, eta_s: float | None = None
    ) -> None:
        """Log values of a step (the log line: 'step 50/800 train: total 0.81, ..., ETA 05:50')."""
        if not self.enabled:
            return
        for name, value in values.items():
            self._csv.writerow([step, split, name, f"{value:.6g}"])
            if math.isfinite(value):
                self._tb.add_scalar(f"{split}/{name}", value, step)
        self._file.flush()
        shown = ", ".join(f"{k} {v:.4g}" for k, v in values.items() if k in SHOWN)
        if eta_s is not None:
            shown += f", ETA {format_eta(eta_s)}"
        log.info("step %s %s: %s", step if total is None else f"{step}/{total}", split, shown)

    def graph(self, model, inputs: tuple) -> None:
        """The graph of model (a torch Module) traced on inputs (a tuple of tensors), TensorBoard's GRAPHS
        tab. A model that does not trace is a warning: the graph is a view, never a reason to stop training."""
        if not self.enabled:
            return
        import warnings

        from torch.jit import TracerWarning

        try:
            with warnings.catch_warnings():  # the shape checks at the boundary become constants: as meant
                warnings.simplefilter("ignore", TracerWarning)
                self._tb.add_graph(model, inputs, use_strict_trace=False)
        except Exception as exc:  # tracing raises whatever the traced code raises
            log.warning("the model graph is not in TensorBoard: tracing failed (%s: %s)", type(exc).__name__, exc)

    def trajectory(self, step: int, poses: dict | None) -> None:
        """Image ``val/trajectory`` at step: the top view of poses (name -> (M + 1, 4, 4), see
        trainer.train.validation_poses); nothing for None."""
        if not self.enabled or poses is None:
            return
        from trainer.report import plot_top_view

        title = f"validation windows at step {step}: {len(next(iter(poses.values()))) - 1} pairs chained"
        self._tb.add_figure("val/trajectory", plot_top_view(poses, title), step, close=True)

    def finish(self, step: int, final: dict[str, float]) -> None:
        """The flattened config as hparams with the final metrics (``final/<name>``), also as scalars at step."""
        if not self.enabled:
            return
        from torch.utils.tensorboard.summary import hparams

        metrics = {f"final/{k}": float(v) for k, v in final.items() if math.isfinite(v)}
        for summary in hparams(flatten_config(self._config), metrics):
            self._tb.file_writer.add_summary(summary)
        for tag, value in metrics.items():
            self._tb.add_scalar(tag, value, step)

    def close(self) -> None:
        if self.enabled:
            self._tb.close()
            self._file.close()


LONG_RUN_S = 3600.0  # on a CPU, a run longer than this is told of the faster alternatives


def forecast(steps_left: int, seconds_per_step: float, device, preset: str) -> str:
    """Log (and return) how long the rest of the run takes at the measured pace; on a CPU, a run longer
    than LONG_RUN_S is a warning that names the alternatives: a GPU, a smaller preset or config."""
    total = steps_left * seconds_per_step
    text = (
        f"{getattr(device, 'type', device)}: {steps_left} steps left at {seconds_per_step:.3g} s per step: "
        f"this run takes about {human_duration(total)} more here"
    )
    if getattr(device, "type", device) != "cpu" or total <= LONG_RUN_S:
        log.info("%s", text)
        return text
    smaller = "--set preset=small (the small network, 320x128)" if preset != "small" else "fewer --steps or --epochs"
    text += (
        f". A CUDA GPU trains the {preset} preset far faster (--device cuda, bf16 by default where it is "
        f"supported); on this CPU train a smaller run: --config demo (the small network, 800 steps, minutes) "
        f"or {smaller}"
    )
    log.warning("%s", text)
    return text


def human_duration(seconds: float) -> str:
    """'45 s', '12 min', '5.3 hours', '14 days' (a run's length in words)."""
    if not math.isfinite(seconds):
        return "an unknown time"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} hours"
    return f"{seconds / 86400:.0f} days"


def config_markdown(config: dict) -> str:
    """The config as a JSON code block in TensorBoard's markdown (indented lines)."""
    return "\n".join("    " + line for line in json.dumps(config, indent=2, sort_keys=True).splitlines())


def flatten_config(config: dict, prefix: str = "") -> dict[str, float | int | str]:
    """Nested config -> {"model.use_imu": "true", "batch_size": 32, ...}: hparams take numbers and text;
    booleans, lists and None become JSON text (torch would turn a bool into the number 1)."""
    out: dict[str, float | int | str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out |= flatten_config(value, f"{name}.")
        elif isinstance(value, int | float | str) and not isinstance(value, bool):
            out[name] = value
        else:
            out[name] = json.dumps(value)
    return out


def training_folder(checkpoint: Path) -> Path | None:
    """The training run a checkpoint lies in (its folder holds config.json and tb/), else None."""
    folder = Path(checkpoint).parent
    return folder if (folder / "config.json").is_file() and (folder / "tb").is_dir() else None


def log_evaluation(folder: Path, step: int, table: dict, plots: dict[str, Path], prefix: str = "eval") -> None:
    """Evaluation figures into the run's TensorBoard at the checkpoint's step.

    table: :func:`trainer.metrics.metrics_table` of one model: scalars ``<prefix>/<method>/<figure>`` (mean
    over sequences) and ``<prefix>/<sequence>/<method>/<figure>``; plots: name -> PNG, shown as images
    ``<prefix>/<name>``. prefix: 'eval', or one that names the perturbation applied.
    """
    from matplotlib.image import imread
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(folder / "tb")) as tb:
        for method, row in table.items():
            scalars = {f"{prefix}/{method}/{k}": v for k, v in row["mean"].items()}
            for sequence, figures in row["sequences"].items():
                scalars |= {f"{prefix}/{sequence}/{method}/{k}": v for k, v in figures.items()}
            for tag, value in scalars.items():
                if isinstance(value, int | float) and math.isfinite(value):
                    tb.add_scalar(tag, value, step)
        for name, png in plots.items():
            tb.add_image(f"{prefix}/{name}", imread(png)[..., :3], step, dataformats="HWC")
    log.info("evaluation at step %d logged to %s", step, folder / "tb")


SHOWN = ("total", "flow", "imu", "vio", "lr", "steps_per_s")
