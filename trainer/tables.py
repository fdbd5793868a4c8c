"""Markdown tables of the PointFlow-protocol metrics (:func:`trainer.metrics.compute_all_metrics`)
in the papers' scales: CD x 10^3, EMD x 10, JSD x 10^2, COV and 1-NNA in percent."""
from __future__ import annotations

import math

__all__ = [
    "PAPER_SCALES",
    "scale_columns",
    "paper_scale_cell",
    "format_table",
]

# (result key, column header, factor to the papers' scale) per metric
PAPER_SCALES = (("MMD-CD", "MMD-CD (x10^3)", 1e3), ("COV-CD", "COV-CD (%)", 100.0),
                ("1-NNA-CD", "1-NNA-CD (%)", 100.0), ("MMD-EMD", "MMD-EMD (x10)", 10.0),
                ("COV-EMD", "COV-EMD (%)", 100.0), ("1-NNA-EMD", "1-NNA-EMD (%)", 100.0),
                ("JSD", "JSD (x10^2)", 100.0))


def scale_columns(jsd_mode: str | None = None) -> tuple:
    """PAPER_SCALES with the JSD header naming its grid ("JSD dpm3d (x10^2)"): the two grids of
    :func:`trainer.metrics.jsd_between_point_cloud_sets` differ by up to 7x, so every table says
    which one its column holds."""
    if jsd_mode is None:
        return PAPER_SCALES
    return tuple((k, f"JSD {jsd_mode} (x10^2)" if k == "JSD" else h, f) for k, h, f in PAPER_SCALES)


def paper_scale_cell(value, scale: float) -> str:
    """One table cell: value x scale to 2 decimals, "n/a" for a missing or NaN value."""
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value * scale:.2f}"


def format_table(result: dict, label: str = "ours") -> str:
    """Markdown table of a :func:`compute_all_metrics` result in the papers' scales:
    CD x 10^3, EMD x 10, JSD x 10^2, COV and 1-NNA in percent; the JSD header names its grid."""
    proto = result.get("protocol")
    columns = scale_columns(proto["jsd_mode"] if proto else None)
    head = "| | " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    cells = [paper_scale_cell(result.get(key), scale) for key, _, scale in columns]
    row = f"| {label} | " + " | ".join(cells) + " |"
    lines = [head, rule, row]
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
                     f"JSD grid={proto['jsd_mode']} ({proto['jsd_resolution']}^3"
                     f"{', inside radius 0.5: the published one' if proto['jsd_mode'] == 'dpm3d' else ' over [-1, 1]^3: not the published one'}).")
    return "\n".join(lines)
