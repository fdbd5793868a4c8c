"""The report's text: the comparison table (Markdown, and transposed for a terminal) and
report.md, from the record `trainer.report.run_report` writes to metrics.json."""

from __future__ import annotations

from .gdk import GaussianSchedule
from .tables import format_table, paper_scale_cell, scale_columns

__all__ = ["render_table", "render_markdown", "rich_table", "yardstick_ratios"]


def _table(report: dict) -> tuple[list[str], list[list[str]]]:
    """The comparison's header and rows (one per kernel, then the replayed shapes), formatted."""
    columns = scale_columns(report.get("evaluation", {}).get("jsd_mode"))
    head = ["kernel"] + [h for _, h, _ in columns] + ["sampling steps", "NFE / shape", "s / shape", "train s"]
    rows = []
    for kernel, k in report["kernels"].items():
        cells = [paper_scale_cell(k["metrics"].get(key), scale) for key, _, scale in columns]
        cells += [str(k["sampling"]["sampling_steps"]), str(k["sampling"]["nfe_per_shape"]),
                  f"{k['sampling']['seconds_per_shape']:.3f}", f"{k['train']['wall_seconds']:.0f}"]
        rows.append([kernel.upper(), *cells])
    if report.get("replayed"):
        cells = [paper_scale_cell(report["replayed"]["metrics"].get(key), scale) for key, _, scale in columns]
        rows.append([f"{report['replayed']['n']} training shapes replayed (seeded random subset)", *cells, "-", "-", "-", "-"])
    return head, rows


def render_table(report: dict) -> str:
    """The Markdown comparison table: one row per kernel, metrics in the papers' scales."""
    head, rows = _table(report)
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def yardstick_ratios(report: dict, kernel: str = "ddk") -> dict[str, float] | None:
    """A kernel's MMD-CD and COV-CD over those of the replayed training shapes (None without them)."""
    rep = report.get("replayed")
    if not rep:
        return None
    k, r = report["kernels"][kernel]["metrics"], rep["metrics"]
    ratio = lambda a, b: float(a / b) if b else float("nan")  # noqa: E731
    return {"mmd_cd": ratio(k["MMD-CD"], r["MMD-CD"]), "cov_cd": ratio(k["COV-CD"], r["COV-CD"])}


def rich_table(report: dict):
    """The comparison transposed (one column per kernel), so it fits a terminal."""
    from rich.table import Table

    head, rows = _table(report)
    table = Table(title=f"DDK vs GDK on {report['data']['n_references']} {report['data']['reference_split']} shapes")
    table.add_column("")
    for row in rows:
        table.add_column(row[0], justify="right")
    for i, name in enumerate(head[1:], start=1):
        table.add_row(name, *(row[i] for row in rows))
    return table


def render_markdown(report: dict) -> str:
    d, b, s, env = report["data"], report["budget"], report["seeds"], report["environment"]
    ddk, gdk = report["kernels"]["ddk"], report["kernels"]["gdk"]
    proto_line = format_table(ddk["metrics"]).splitlines()[-1]
    splits = ", ".join(f"{k} {v}" for k, v in d["splits"].items())
    return "\n".join([
        f"# DDK vs GDK: {report['experiment']} ({d['reference_split']} split, {d['n_references']} reference shapes)",
        "",
        render_table(report),
        "",
        "MMD lower is better, COV higher, 1-NNA nearest 50% (0% = memorised, 100% = separable), JSD lower. "
        "NFE: regressor evaluations per generated shape. s / shape: sampling wall time per shape on "
        f"{ddk['sampling']['device']} (GDK / DDK: {_ratio(gdk, ddk)}x); train s: wall seconds of the fit.",
        "",
        *_yardstick_lines(report),
        "## Setup",
        "",
        f"- **data**: `{d['source']}` ({d['count'] or 'all'} shapes, task {d['task']}), store `{d['store']}`; "
        f"splits {splits}; {d['points_per_shape']} points per shape; DDK {d['ddk_steps']} steps, "
        f"a frame every {d['ddk_interval']}",
        f"- **normalisation**: store `{d['store_normalization']}`; before the metrics "
        f"`{report['evaluation']['normalization']}`",
        f"- **metrics**: {proto_line}",
        f"- **budget (both kernels)**: model {b['model_size']}, conditioning {b['conditioning']} "
        f"(latent {b['latent_dim']}, prior {b['prior']}, KL weight {b['kl_weight']:g}), batch {b['batch_size']}, "
        f"{b['max_steps']} steps, lr {b['lr']:g}, weight decay {b['weight_decay']:g}; DDK training noise beta "
        f"{b['beta']:g}, step sampling {ddk['train']['budget'].get('step_sampling', 'uniform')}, target {ddk['train']['budget'].get('target', 'step')}, set term {ddk['train']['budget'].get('chamfer_weight', 0):g}, inputs {ddk['train']['budget'].get('inputs', 'frames')}; both: latent pathway {_pathways(ddk, gdk)}, latent schedule {b.get('latent_schedule', 'joint')}, EMA {b.get('ema_decay', 0):g}, gradient clip {b.get('grad_clip', 0):g}, warm-up {b.get('warmup_steps', 0)}; GDK {gdk['train']['budget']['gdk_steps']} DDPM steps, betas linear "
        f"{GaussianSchedule.beta_start:g} .. {GaussianSchedule.beta_end:g}",
        f"- **training**: DDK {ddk['train']['wall_seconds']:.0f} s, GDK {gdk['train']['wall_seconds']:.0f} s wall "
        f"(median {_rate(ddk)} / {_rate(gdk)} samples/s; device {env['device']}, {env['threads']} thread(s))",
        f"- **seeds**: experiment {s['experiment']}, train {s['train']}, sample {s['sample']}"
        + (f", EMD subsample {s['emd_subsample']}" if s["emd_subsample"] is not None else ""),
        f"- **commit**: `{report['commit']}` (git HEAD; uncommitted changes are not recorded); spec "
        f"`{report['spec']}`; torch {env['torch']}, python {env['python']}",
        "",
        "## Pictures",
        "",
        "| DDK samples | GDK samples | reference shapes |",
        "|---|---|---|",
        "| ![](samples_ddk.png) | ![](samples_gdk.png) | ![](reference.png) |",
        "",
        "Training loss (each kernel in its own units): ![](loss.png)",
        "",
    ])


def _yardstick_lines(report: dict) -> list[str]:
    lines = []
    for kernel in report["kernels"]:
        r = yardstick_ratios(report, kernel)
        if r is not None:
            lines.append(f"- {kernel.upper()} against the replayed training shapes: MMD-CD {r['mmd_cd']:.2f}x, "
                         f"COV-CD {r['cov_cd']:.2f}x")
    return lines + [""] if lines else []


def _ratio(a: dict, b: dict) -> str:
    den = b["sampling"]["seconds_per_shape"]
    return f"{a['sampling']['seconds_per_shape'] / den:.1f}" if den > 0 else "n/a"


def _rate(k: dict) -> str:
    r = k["train"]["samples_per_s_median"]
    return "n/a" if r is None else f"{r:.1f}"


def _pathways(ddk: dict, gdk: dict) -> str:
    """The latent pathway (and codes) of both models, or of each where they differ (GDK has no
    basis pathway, so no projection codes)."""
    def name(k: dict) -> str:
        budget = k["train"]["budget"]
        codes = budget.get("latent_codes", "encoder")
        return budget.get("latent_pathway", "film") + ("" if codes == "encoder" else f" with {codes} codes")

    a, b = name(ddk), name(gdk)
    return a if a == b else f"DDK {a}, GDK {b} (the basis is over the DDK template's vertices)"
