"""A second kernel for the shapes the first one fails (mesh DDK, ``[ddk] retry_with``).

No one setting of the sphere-to-mesh kernel meets #14's goals on every mesh: the quadrupeds' legs
need the webs unzipped and a strong vertex transport, and that transport folds beast, ogre and
cheburashka, which the plain kernel fits (data_specs/README.md, "One kernel for all ten"). The
target is the kernel's input, so whether a run met the goals can be told before it is stored: the
deform stage measures each final mesh against its target's samples and mesh, runs the spec's
retry kernel on the shapes that miss a goal, and keeps whichever run misses fewer, or as many by
less (the first on a full tie, so a retry never replaces a run with a worse one). Rig fits do the same with their restarts.

The goals are :func:`pipeline.quality_report.quality_against_target`'s columns, the ones
`ddm-pipeline quality` prints, at the thresholds of the spec's ``retry_*`` fields.
Letters: V vertices, F faces, M target samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data_specs.spec import DDKSection

from .quality_report import quality_against_target


@dataclass(frozen=True)
class Goals:
    """The largest inverted share of the faces, chamfer over the sampling floor and share of the
    area off the target a run may have and still count as met; self-intersections may not exceed
    the target's own."""

    inverted: float = 0.01
    chamfer_to_floor: float = 2.0
    off_target: float = 0.02

    @classmethod
    def from_section(cls, ddk: DDKSection) -> "Goals":
        return cls(ddk.retry_inverted_above, ddk.retry_chamfer_above, ddk.retry_off_target_above)


@dataclass(frozen=True)
class Verdict:
    """One final mesh against the goals: the measured values and the names of the goals missed."""

    inverted: float
    chamfer_to_floor: float
    off_target: float
    self_intersecting: int
    target_self_intersecting: int
    missed: tuple[str, ...]
    # how far past the goals: the sum, over the goals missed, of the value over its threshold
    # (self-intersections over the target's own, at least 1); 0 when none is missed
    excess: float = 0.0

    def summary(self) -> str:
        return (f"{100 * self.inverted:.2f}% inverted, {self.chamfer_to_floor:.2f}x the floor, "
                f"{100 * self.off_target:.2f}% off the target, {self.self_intersecting} self-intersecting "
                f"(target {self.target_self_intersecting})")


def judge(vertices: np.ndarray, faces: np.ndarray, template: np.ndarray, target_points: np.ndarray,
          target_normals: np.ndarray, target_mesh: tuple[np.ndarray, np.ndarray], seed: int, goals: Goals,
          reference: dict | None = None) -> Verdict:
    """A final mesh (vertices (V, 3), the template's faces (F, 3) and vertices (V, 3)) against its
    target: samples (M, 3) with normals (M, 3) and mesh (vertices, faces); `seed` draws the
    floor's fresh samples (`ddm-pipeline quality` uses the shape's row). `reference`: the
    target's :func:`pipeline.quality.target_reference` for that seed and vertex count, when
    already computed (it depends on the target only, not on the run). A mesh with a NaN or inf
    coordinate (a diverged run) misses every goal, with an infinite excess."""
    v = np.asarray(vertices, np.float64)
    if not np.isfinite(v).all():  # a diverged run misses everything; a later try may still fit
        nan = float("nan")
        return Verdict(nan, nan, nan, 0, 0, ("inverted", "chamfer", "off_target", "self_intersecting"), float("inf"))
    q = quality_against_target(v, faces, np.asarray(template, np.float64), target_points, target_normals, target_mesh,
                               seed, reference=reference)
    fit = q["chamfer_to_floor"]
    crossings, own = int(q["self_intersecting_faces"]), int(q["target_self_intersecting_faces"])
    measured = (("inverted", float(q["inverted_fraction"]), goals.inverted),
                ("chamfer", float(fit), goals.chamfer_to_floor),
                ("off_target", float(q["off_target_area_fraction"]), goals.off_target),
                ("self_intersecting", float(crossings), float(own)))
    missed = tuple(name for name, value, limit in measured if value > limit)
    excess = sum(value / max(limit, 1.0 if name == "self_intersecting" else 1e-300)
                 for name, value, limit in measured if name in missed)
    return Verdict(measured[0][1], measured[1][1], measured[2][1], crossings, own, missed, float(excess))


def keep_retry(first: Verdict, retry: Verdict) -> bool:
    """Whether a later run replaces the one kept so far: it misses fewer goals, or as many by less
    (a smaller `excess`: a deer whose legs are apart at 2.2x the floor over one webbed at 2.9x,
    but not a beast folded 2.7% over one at 2.01x); a full tie keeps the earlier run."""
    return (len(retry.missed), retry.excess) < (len(first.missed), first.excess)


def run_label(run: int) -> str:
    """A store's kernel_run in words: 0 "first run", 1 "retry", then 2 k "first kernel, noise
    restart k" and 2 k + 1 "retry, noise restart k" (``[ddk] retry_seeds``)."""
    if run == 0:
        return "first run"
    restart, retry = divmod(int(run), 2)
    return ("retry" if retry else "first kernel") + (f", noise restart {restart}" if restart else "")
