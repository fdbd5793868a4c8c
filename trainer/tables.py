"""Markdown tables of the PointFlow-protocol metrics (:func:`trainer.metrics.compute_all_metrics`)
in the papers' scales: CD x 10^3, EMD x 10, JSD x 10^2, COV and 1-NNA in percent."""
from __future__ import annotations

import math

__all__ = [
    "PAPER_SCALES",
    "paper_scale_cell",
    "format_table",
]

# (result key, column header, factor to the papers' scale) per metric
PAPER_SCALES = (("MMD-CD", "MMD-CD (x10^3)", 1e3), ("COV-CD", "COV-CD (%)", 100.0),
                ("1-NNA-CD", "1-NNA-CD (%)", 100.0), ("MMD-EMD", "MMD-EMD (x10)", 10.0),
                ("COV-EMD", "COV-EMD (%)", 100.0), ("1-NNA-EMD", "1-NNA-EMD (%)", 100.0),
                ("JSD", "JSD (x10^2)", 100.0))


def paper_scale_cell(value, scale: float) -> str:
    """One table cell: value x scale to 2 decimals, "n/a" for a missing or NaN value."""
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value * scale:.2f}"


def format_table(result: dict, label: str = "ours") -> str:
    """Markdown table of a :func:`compute_all_metrics` result in the papers' scales:
    CD x 10^3, EMD x 10, JSD x 10^2, COV and 1-NNA in percent."""
    head = "| | " + " | ".join(h for _, h, _ in PAPER_SCALES) + " |"
    rule = "|---|" + "---:|" * len(PAPER_SCALES)
    cells = [paper_scale_cell(result.get(key), scale) for key, _, scale in PAPER_SCALES]
    row = f"| {label} | " + " | ".join(cells) + " |"
    lines = [head, rule, row]
    proto = result.get("protocol")
    if proto:
        emd_note = proto["emd"]
        if proto["emd"] == "approx":
            emd_note += f" (certified rel. error <= {proto['emd_certified_rel_error_max']:.1e})"
        if proto["emd"] != "none" and proto.get("emd_points") and proto["emd_points"] < proto["n_points"]:
            emd_note += f" on a {proto['emd_points']}-point subsample per cloud"
        lines.append("")
        lines.append(f"{proto['name']} protocol: {proto['n_samples']} samples x "
                     f"{proto['n_references']} references x {proto['n_points']} points, "
                     f"normalization={proto['normalization']}, EMD={emd_note}, "
                     f"JSD mode={proto['jsd_mode']} ({proto['jsd_resolution']}^3).")
    return "\n".join(lines)
