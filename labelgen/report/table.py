"""The table of a labelling run (one line per sequence, from labelgen.run.summary's rows) and the line of
where its time went."""

from __future__ import annotations

from labelgen.report.flow_truth import format_figures


def format_timing(seconds: dict[str, float], pairs: int) -> str:
    """One line of where a labelling run's time went (RunSummary.seconds over its pairs labelled), e.g.
    'time per pair (median of 40 pairs, one core each): read 7 ms, disparity 15 ms, ...; a pair 170 ms'."""
    if not seconds:
        return "time per pair: no pairs labelled in this run"
    stages = ", ".join(f"{name} {1000 * s:.0f} ms" for name, s in seconds.items() if name != "pair")
    return f"time per pair (median of {pairs} pairs, one core each): {stages}; a pair {1000 * seconds['pair']:.0f} ms"


def format_table(rows: list[dict]) -> str:
    """A plain-text table, one line per sequence."""
    header = [
        "sequence",
        "pairs",
        "rejected",
        "fitness",
        "coverage",
        "t err cm",
        "r err deg",
        "scale",
        "t_rel %",
        "r_rel deg/100m",
        "flow EPE px",
    ]
    lines = [header]
    for r in rows:
        lines.append(
            [
                r["sequence"],
                str(r["pairs"]),
                str(r["rejected"]),
                f"{r['fitness']:.3f}",
                f"{100 * r['coverage']:.1f} %",
                _fmt(r, "t_err_med_cm", "{:.2f}"),
                _fmt(r, "r_err_med_deg", "{:.4f}"),
                _fmt(r, "scale_med", "{:.4f}"),
                _fmt(r, "t_rel", "{:.3f}"),
                _fmt(r, "r_rel", "{:.3f}"),
                _fmt(r, "flow_epe", "{:.3f}"),
            ]
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = ["  ".join(cell.rjust(w) for cell, w in zip(line, widths, strict=True)) for line in lines]
    for r in rows:
        if r["reasons"]:
            text.append(f"{r['sequence']} rejected: " + ", ".join(f"{k} x{n}" for k, n in sorted(r["reasons"].items())))
        if "scale_med" in r:
            text.append(
                f"{r['sequence']}: label step / true step median {r['scale_med']:.4f} "
                f"(5-95 % {r['scale_p05']:.4f}-{r['scale_p95']:.4f}); per-pair error p95 "
                f"{r['t_err_p95_cm']:.2f} cm, {r['r_err_p95_deg']:.4f} deg"
            )
        if "against_truth" in r:
            text.append(f"{r['sequence']} labels against the true flow: {format_figures(r['against_truth'])}")
        if "segments" not in r and "t_err_med_cm" in r:
            text.append(f"{r['sequence']}: t_rel/r_rel need a path of more than 100 m")
    return "\n".join(text)


def _fmt(row: dict, key: str, spec: str) -> str:
    return spec.format(row[key]) if key in row else "-"
