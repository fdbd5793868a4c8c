"""Step rules: the one place that knows what a kernel's network predicts and how sampling steps.

Like diffusers' schedulers beside its models, a rule turns

* a training pair (a batch of :class:`trainer.data.TrajectoryPairs`) into the network's input,
  its time and the loss of the network's output ``phi`` (:meth:`StepRule.loss`);
* the network's output into the next sampling state (:meth:`StepRule.reverse_step`), from the
  state :meth:`StepRule.start` gives, over the steps :meth:`StepRule.plan` lists.

The network (:class:`trainer.network.DDMNetwork`) returns ``phi`` only and knows no kernel.
A new kernel is one new class here plus its name in :data:`RULES`.

Rules (``[train] kernel`` / ``target``):

``ddk`` / ``step`` (:class:`PaperStep`, the paper's Alg. 2 and 3):
    x_in = x_t + eps, eps ~ N(0, beta I); prediction x_in + s * phi of x_{t-1};
    loss |x_in + s phi - x_{t-1}|^2 / s^2 with s the RMS step of the store.
``ddk`` / ``data_end`` (:class:`DataEndStep`):
    the network predicts the data end x_0 (frame 0, the template deformed onto the shape),
    x0_hat = x_in + s * phi, loss |x0_hat - x_0|^2 / s^2 with s the RMS distance of a frame to
    its data end.  A reverse step from frame k to frame j < k moves the fraction
    1 - r_j / r_k of the way to x0_hat, where r_k is the store's RMS distance of frame k to the
    data end, so each step covers the share of the remaining displacement the DDK covered.
    The first step out of the template must then carry the whole shape in z: the target is the
    whole remaining displacement at every frame, never a small step whose mean is about 0.
``gdk`` (:class:`GaussianStep`, the DPM3D baseline): DDPM epsilon prediction on the target points.

All losses are per pair, (B,), in units where a zero output scores about 3 (identity).
Shape letters: B batch, N points, K frames.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor

from data_specs.spec import DATA_END_INPUTS, TARGETS

from .gdk import GaussianSchedule

__all__ = ["TARGETS", "StepRule", "PaperStep", "DataEndStep", "GaussianStep", "TrainingInput", "ReverseStep",
           "build_rule", "remaining_distance", "rule_from_checkpoint", "step_indices"]

Phi = Callable[[Tensor, Tensor], Tensor]  # (x_in (B, N, 3), t (B,)) -> phi (B, N, 3)


@dataclass
class TrainingInput:
    """What the network sees for a batch, and what a zero output would score."""

    x_in: Tensor  # (B, N, 3)
    t: Tensor  # (B,) the time fed to the network, in [0, 1]
    identity: Tensor  # (B,) the loss of phi = 0 (detached)
    target: Tensor  # (B, N, 3)


@dataclass(frozen=True)
class ReverseStep:
    """One sampling step: from frame/level `index` to `next_index` (rule-specific meaning)."""

    index: int
    next_index: int
    t: float  # the time fed to the network


def step_indices(n_frames: int, steps: int) -> list[int]:
    """Frame indices visited from the template (K-1) to the data end (0); `steps` = 0 means all."""
    if steps <= 0 or steps >= n_frames - 1:
        return list(range(n_frames - 1, -1, -1))
    return sorted({int(round(v)) for v in np.linspace(n_frames - 1, 0, steps + 1)}, reverse=True)


def _noise(shape, generator: torch.Generator, device, std: float) -> Tensor:
    return torch.randn(shape, generator=generator).to(device) * std


class StepRule:
    """Interface of every rule; see the module docstring."""

    kind: str = ""
    # Whether samples are the template deformed (its vertices moved, its faces valid, pairs of
    # stored frames scoreable, a sampling-noise beta to set) or fresh clouds (GDK).
    deforms_template: ClassVar[bool] = False

    def training_input(self, batch: dict, generator: torch.Generator) -> TrainingInput:
        raise NotImplementedError

    def loss(self, phi: Tensor, inp: TrainingInput) -> Tensor:
        """(B,) per-pair loss of the network output phi (B, N, 3)."""
        raise NotImplementedError

    def start(self, n: int, generator: torch.Generator, device) -> Tensor:
        """(n, N, 3) the state sampling starts from."""
        raise NotImplementedError

    def plan(self, steps: int = 0) -> list[ReverseStep]:
        """The reverse steps of one sample; `steps` = 0 means the trained number."""
        raise NotImplementedError

    def reverse_step(self, x: Tensor, step: ReverseStep, phi: Phi, generator: torch.Generator) -> Tensor:
        """The next state (B, N, 3) from x (B, N, 3)."""
        raise NotImplementedError

    def visited_times(self, steps: int = 0) -> list:
        """The diffusion times a sample passes through, start first."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        """JSON-friendly description (the checkpoint's ``step_rule``); the template is stored apart."""
        raise NotImplementedError


@dataclass
class _DDKRule(StepRule):
    deforms_template: ClassVar[bool] = True
    template: Tensor  # (V, 3)
    frame_times: list[int]  # (K,) t_k, data end first
    steps: int  # T
    beta: float  # variance of the noise added to x_t, in training and sampling
    scale: float  # units of phi
    chamfer_weight: float = 0.0  # weight of the set term: chamfer of the prediction to its target frame

    def _time(self, k: int) -> float:
        return self.frame_times[k] / self.steps

    def start(self, n: int, generator: torch.Generator, device) -> Tensor:
        return self.template.to(device).unsqueeze(0).expand(n, -1, -1).clone()

    def plan(self, steps: int = 0) -> list[ReverseStep]:
        ks = step_indices(len(self.frame_times), steps)
        return [ReverseStep(k, j, self._time(k)) for k, j in zip(ks[:-1], ks[1:])]

    def visited_times(self, steps: int = 0) -> list:
        return [self.frame_times[k] for k in step_indices(len(self.frame_times), steps)]

    def _noised(self, x: Tensor, generator: torch.Generator) -> Tensor:
        return x + _noise(x.shape, generator, x.device, self.beta**0.5)

    def _loss_against(self, prediction: Tensor, target: Tensor) -> Tensor:
        per_point = ((prediction - target) ** 2).sum(-1).mean(-1)
        if self.chamfer_weight > 0:
            per_point = per_point + self.chamfer_weight * set_chamfer(prediction, target)
        return per_point / self.scale**2

    def loss(self, phi: Tensor, inp: TrainingInput) -> Tensor:
        return self._loss_against(inp.x_in + self.scale * phi, inp.target)

    def _dict(self) -> dict:
        return {"kind": self.kind, "frame_times": list(self.frame_times), "steps": self.steps, "beta": self.beta,
                "scale": float(self.scale), "chamfer_weight": float(self.chamfer_weight)}


@dataclass
class PaperStep(_DDKRule):
    """The paper's rule: phi regresses x_{t-1} from x_t + eps (Alg. 2); sampling applies it (Alg. 3)."""

    kind: str = "ddk_step"
    target_key = "x_prev"  # the batch entry phi's prediction must equal

    def training_input(self, batch: dict, generator: torch.Generator) -> TrainingInput:
        x_t, target = batch["x_t"], batch[self.target_key]
        x_in = self._noised(x_t, generator)
        identity = self._loss_against(x_t, target).detach()
        return TrainingInput(x_in, batch["t"], identity, target)

    def share(self, step: ReverseStep) -> float:
        """How much of the way to the prediction a reverse step moves: all of it."""
        return 1.0

    def reverse_step(self, x: Tensor, step: ReverseStep, phi: Phi, generator: torch.Generator) -> Tensor:
        x_in = self._noised(x, generator)
        offset = self.scale * phi(x_in, torch.full((x.shape[0],), step.t, device=x.device))
        return x_in + self.share(step) * offset

    def to_dict(self) -> dict:
        return self._dict()


@dataclass
class DataEndStep(PaperStep):
    """phi predicts the data end x_0; a step moves the DDK's share of the remaining way to it."""

    remaining: list[float] = field(default_factory=list)  # (K,) RMS distance of frame k to frame 0
    inputs: str = "frames"  # "frames": phi sees the DDK frames; "sampler": the states reverse_step reaches
    kind: str = "ddk_data_end"
    target_key = "x_end"

    def __post_init__(self) -> None:
        if self.inputs not in DATA_END_INPUTS:
            raise ValueError(f"inputs must be one of {DATA_END_INPUTS}, got {self.inputs!r}")
        r = np.asarray(self.remaining, dtype=np.float64)
        if r.shape != (len(self.frame_times),) or not np.isfinite(r).all() or (r[1:] <= 0).any():
            raise ValueError(f"remaining must hold {len(self.frame_times)} finite distances, positive after the "
                             f"first, got {self.remaining}")

    def sampler_state(self, x_end: Tensor, k: Tensor) -> Tensor:
        """(B, V, 3) the state the reverse steps reach at frame k (B,) when every prediction is the
        data end x_end (B, V, 3): x_end + (r_k / r_{K-1}) (template - x_end), whatever the plan."""
        r = torch.as_tensor(self.remaining, dtype=x_end.dtype, device=x_end.device)
        c = (r[k.to(x_end.device)] / r[-1]).view(-1, 1, 1)
        return x_end + c * (self.template.to(x_end) - x_end)

    def training_input(self, batch: dict, generator: torch.Generator) -> TrainingInput:
        if self.inputs == "frames":
            return super().training_input(batch, generator)
        x_t = self.sampler_state(batch[self.target_key], batch["k"])
        return super().training_input({**batch, "x_t": x_t}, generator)

    def fraction(self, k: int, j: int) -> float:
        """Share of the remaining displacement a step from frame k to frame j < k covers: 1 - r_j / r_k."""
        return 1.0 - self.remaining[j] / self.remaining[k]

    def share(self, step: ReverseStep) -> float:
        return self.fraction(step.index, step.next_index)

    def to_dict(self) -> dict:
        return {**self._dict(), "remaining": [float(r) for r in self.remaining], "inputs": self.inputs}


@dataclass
class GaussianStep(StepRule):
    """DDPM on the target points (the GDK baseline): phi is the predicted noise epsilon."""

    n_points: int
    schedule: GaussianSchedule = field(default_factory=GaussianSchedule)
    kind: str = "gdk"

    def training_input(self, batch: dict, generator: torch.Generator) -> TrainingInput:
        x_data = batch["x_data"]
        steps = self.schedule.steps
        t_index = torch.randint(0, steps, (x_data.shape[0],), generator=generator).to(x_data.device)
        eps = torch.randn(x_data.shape, generator=generator).to(x_data.device)
        x_noisy = self.schedule.noised(x_data, t_index, eps)
        identity = (eps**2).sum(-1).mean(-1)
        return TrainingInput(x_noisy, (t_index.float() + 1) / steps, identity, eps)

    def loss(self, phi: Tensor, inp: TrainingInput) -> Tensor:
        return ((phi - inp.target) ** 2).sum(-1).mean(-1)

    def start(self, n: int, generator: torch.Generator, device) -> Tensor:
        return torch.randn((n, self.n_points, 3), generator=generator).to(device)

    def plan(self, steps: int = 0) -> list[ReverseStep]:
        s = self.schedule.steps
        return [ReverseStep(ti, ti - 1, (ti + 1) / s) for ti in range(s - 1, -1, -1)]

    def reverse_step(self, x: Tensor, step: ReverseStep, phi: Phi, generator: torch.Generator) -> Tensor:
        eps_pred = phi(x, torch.full((x.shape[0],), step.t, device=x.device))
        return self.schedule.reverse_step(x, step.index, eps_pred, torch.randn(x.shape, generator=generator).to(x.device))

    def visited_times(self, steps: int = 0) -> list:
        return list(range(self.schedule.steps, -1, -1))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n_points": self.n_points, "gdk_steps": self.schedule.steps}


def nearest_indices(a: Tensor, b: Tensor) -> Tensor:
    """(B, N) index into b (B, M, 3) of the nearest point of each point of a (B, N, 3).

    CPU: an exact KD-tree per cloud (scipy; a dense B x N x M matrix cost about 10x more here);
    CUDA: the dense distances, which a GPU computes faster than it transfers points.
    """
    if a.device.type == "cpu":
        from scipy.spatial import cKDTree

        an, bn = a.detach().numpy(), b.detach().numpy()
        idx = np.stack([cKDTree(bn[i]).query(an[i], k=1)[1] for i in range(len(an))])
        return torch.from_numpy(idx.astype(np.int64))
    return torch.cdist(a.detach(), b.detach()).argmin(-1)


def set_chamfer(a: Tensor, b: Tensor) -> Tensor:
    """Chamfer distance of point sets a (B, N, 3) and b (B, M, 3) -> (B,): squared nearest-neighbour
    distances, averaged per direction and summed (the metric of :mod:`trainer.metrics`).

    Differentiable in a and b: the neighbours are found without gradient, the distances to them
    carry it (the chamfer gradient wherever the nearest neighbour is unique).
    """
    i, j = nearest_indices(a, b), nearest_indices(b, a)
    a_to_b = torch.gather(b, 1, i.unsqueeze(-1).expand(-1, -1, 3))
    b_to_a = torch.gather(a, 1, j.unsqueeze(-1).expand(-1, -1, 3))
    return (a - a_to_b).square().sum(-1).mean(-1) + (b - b_to_a).square().sum(-1).mean(-1)


def _rms(pairs: Iterable[dict], key_a: str, key_b: str, limit: int) -> float:
    """RMS per-coordinate difference of item[key_a] - item[key_b] over the first `limit` items."""
    total, count = 0.0, 0
    for item in pairs:
        total += float(((item[key_a] - item[key_b]) ** 2).mean())
        count += 1
        if count >= limit:
            break
    return max((total / max(count, 1)) ** 0.5, 1e-8)


def remaining_distance(frames_of_shapes: Iterable[np.ndarray]) -> np.ndarray:
    """(K,) RMS per-coordinate distance of frame k to frame 0, over trajectories (K, V, 3) each."""
    total, count = None, 0
    for frames in frames_of_shapes:
        f = np.asarray(frames, dtype=np.float64)
        d = ((f - f[:1]) ** 2).mean(axis=(1, 2))
        total = d if total is None else total + d
        count += 1
    if total is None:
        raise ValueError("remaining_distance: no trajectories")
    return np.sqrt(total / count)


def build_rule(kernel: str, target: str, dataset, meta: dict, beta: float, gdk_steps: int,
               measure_pairs: int = 256, measure_shapes: int = 32, chamfer_weight: float = 0.0,
               inputs: str = "frames") -> StepRule:
    """The rule of a new run, its units measured on the training stream of `dataset`.

    meta: the store facts (template_vertices, frame_times, steps, n_target_points).
    """
    if kernel == "gdk":
        return GaussianStep(int(meta["n_target_points"]), GaussianSchedule(steps=gdk_steps))
    if kernel != "ddk":
        raise ValueError(f"kernel must be ddk or gdk, got {kernel!r}")
    common = dict(template=meta["template_vertices"].float(), frame_times=list(meta["frame_times"]),
                  steps=int(meta["steps"]), beta=float(beta), chamfer_weight=float(chamfer_weight))
    if target == "step":
        return PaperStep(scale=_rms(dataset, "x_t", "x_prev", measure_pairs), **common)
    if target == "data_end":
        remaining = remaining_distance(dataset.training_trajectories(measure_shapes))
        return DataEndStep(scale=_rms(dataset, "x_t", "x_end", measure_pairs), remaining=remaining.tolist(),
                           inputs=inputs, **common)
    raise ValueError(f"target must be one of {TARGETS}, got {target!r}")


def rule_from_checkpoint(ckpt: dict) -> StepRule:
    """The rule a checkpoint was trained with (older checkpoints: the paper's rule, scale from the weights)."""
    template = ckpt["template_vertices"].float()
    d = ckpt.get("step_rule")
    if d is None:  # written before step rules: the paper's rule, its scale a buffer of the network
        if ckpt.get("kernel") == "gdk":
            return GaussianStep(int(ckpt["n_target_points"]), GaussianSchedule(steps=int(ckpt["gdk_steps"])))
        scale = float(ckpt["model"].get("offset_scale", torch.tensor(1.0)))
        return PaperStep(template, list(ckpt["frame_times"]), int(ckpt["steps"]), float(ckpt["train"]["beta"]), scale)
    if d["kind"] == "gdk":
        return GaussianStep(int(d["n_points"]), GaussianSchedule(steps=int(d["gdk_steps"])))
    common = dict(template=template, frame_times=list(d["frame_times"]), steps=int(d["steps"]), beta=float(d["beta"]),
                  scale=float(d["scale"]), chamfer_weight=float(d.get("chamfer_weight", 0.0)))
    if d["kind"] == "ddk_step":
        return PaperStep(**common)
    if d["kind"] == "ddk_data_end":
        return DataEndStep(remaining=list(d["remaining"]), inputs=d.get("inputs", "frames"), **common)
    raise ValueError(f"unknown step rule {d['kind']!r} in the checkpoint")
