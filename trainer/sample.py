"""`ddm-train sample`: paper Algorithm 3 from the stored template, stepped by the checkpoint's rule.

The checkpoint carries the template, its faces, the trained frame times and the step rule
(:mod:`trainer.schedules`), so sampling needs no store and holds no kernel branch.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint, network_state
from .model import ModelConfig
from .network import DDMNetwork
from .schedules import StepRule, rule_from_checkpoint, step_indices

__all__ = ["SampleResult", "load_network", "reverse", "sample", "step_indices", "write_animations", "write_samples"]


@dataclass
class SampleResult:
    samples: np.ndarray  # (n, V, 3)
    trajectory: np.ndarray | None  # (n, S + 1, V, 3): the start state first, the sample last
    times: list[int]  # diffusion times visited, start time first
    seconds: float
    faces: np.ndarray  # (F, 3), empty for point clouds
    task: str = ""  # the store's task: "pointcloud", "mesh" or "face"


def load_network(checkpoint: str | Path, device: torch.device, weights: str = "ema") -> tuple[DDMNetwork, dict]:
    """The trained network (eval mode) and the checkpoint dict.

    weights: "ema" samples with the exponential moving average of the weights when the
    checkpoint holds one (the default, as diffusion models sample), "last" with the last weights.
    """
    ckpt = load_checkpoint(checkpoint)
    net = DDMNetwork(ModelConfig.from_dict(ckpt["model_config"]), ckpt.get("prior", "normal"))
    net.load_state_dict(network_state(ckpt, "ema" if weights == "ema" and ckpt.get("ema") is not None else "model"))
    return net.to(device).eval(), ckpt


def reverse(net: DDMNetwork, rule: StepRule, x: torch.Tensor, z: torch.Tensor | None, generator: torch.Generator,
            steps: int = 0) -> list[torch.Tensor]:
    """Run the rule's reverse steps from x (B, N, 3).  Returns every state, x first."""
    phi = net.phi(z)
    path = [x]
    for step in rule.plan(steps):
        x = rule.reverse_step(x, step, phi, generator)
        path.append(x)
    return path


@torch.no_grad()
def sample(checkpoint: str | Path, n: int = 16, steps: int | None = None, seed: int = 0, trajectory: bool = False,
           device: str | torch.device = "cpu", condition: np.ndarray | None = None, beta: float | None = None,
           batch_size: int = 32, weights: str = "ema") -> SampleResult:
    """Generate n shapes. `condition`: reconstruct these shapes through the encoder (latent mode):
    (n, M, 3) target points, or (n, V, 3) DDK data ends in the template's vertex order for a
    model with latent_codes 'projection' (`net.code_input` is "x_end").

    steps: reverse steps (0 = every trained frame); None = the checkpoint's default, the [sample].steps
    of the spec it was trained from. beta: the sampling noise variance of a DDK rule (None or < 0:
    the training beta).
    """
    device = torch.device(device)
    net, ckpt = load_network(checkpoint, device, weights)
    rule = rule_from_checkpoint(ckpt)
    if steps is None:
        steps = int(ckpt.get("sample_steps", 0))
    if beta is not None and beta >= 0 and rule.deforms_template:
        rule = dataclasses.replace(rule, beta=float(beta))
    gen = torch.Generator().manual_seed(seed)
    # GDK samples are point clouds of the target size: the template's faces do not index them
    faces = ckpt["template_faces"].numpy() if rule.deforms_template else np.empty((0, 3), np.int64)
    out, trajs = [], []
    t0 = time.perf_counter()
    for start in range(0, n, batch_size):
        b = min(batch_size, n - start)
        z = None
        if net.latent:
            if condition is not None:
                z = net.encode(torch.as_tensor(condition[start:start + b], dtype=torch.float32, device=device), sample=False)[0]
            else:
                z = net.prior.sample(b, generator=gen).to(device)
        path = reverse(net, rule, rule.start(b, gen, device), z, gen, steps)
        out.append(path[-1].cpu().numpy())
        if trajectory:
            trajs.append(torch.stack(path, 1).cpu().numpy())
    seconds = time.perf_counter() - t0
    return SampleResult(np.concatenate(out), np.concatenate(trajs) if trajectory else None, rule.visited_times(steps),
                        seconds, faces, ckpt.get("task", ""))


def write_animations(result: SampleResult, out_dir: str | Path, count: int, max_frames: int = 0,
                     view: tuple[float, float] | None = None, progress=None) -> list[Path]:
    """animation/sample_XXXX/ (frame_XXXX.obj for meshes, animation.gif) for the first `count` samples.

    The trajectory must have been kept (`sample(..., trajectory=True)`).  `view` (elevation,
    azimuth) in degrees; None picks the task's default.  Returns the sample folders.
    """
    from data_specs.camera import view_for_task

    from .animation import AnimationStyle, write_animation

    if result.trajectory is None:
        raise ValueError("animations need the trajectory: sample with trajectory=True")
    style = AnimationStyle(view=view or view_for_task(result.task), max_frames=max_frames)
    folders = []
    for i, traj in enumerate(result.trajectory[:count]):
        folder = Path(out_dir) / "animation" / f"sample_{i:04d}"
        write_animation(traj, result.faces if result.faces.size else None, folder, style, times=result.times)
        folders.append(folder)
        if progress is not None:
            progress()
    return folders


def write_samples(result: SampleResult, out_dir: str | Path, grid: int = 16) -> dict[str, Path]:
    """samples.npy, one PLY (points) / OBJ with normals (meshes) per sample, samples.png, trajectory.npy."""
    import trimesh

    from .plots import plot_sample_grid

    out = Path(out_dir)
    (out / "shapes").mkdir(parents=True, exist_ok=True)
    np.save(out / "samples.npy", result.samples.astype(np.float32))
    for i, pts in enumerate(result.samples):
        if result.faces.size:
            mesh = trimesh.Trimesh(pts, result.faces, process=False)
            mesh.export(out / "shapes" / f"sample_{i:04d}.obj", include_normals=True)
        else:
            trimesh.PointCloud(pts).export(out / "shapes" / f"sample_{i:04d}.ply")
    files = {"samples": out / "samples.npy", "shapes": out / "shapes",
             "grid": plot_sample_grid(result.samples[:grid], out / "samples.png", result.faces if result.faces.size else None)}
    if result.trajectory is not None:
        np.save(out / "trajectory.npy", result.trajectory.astype(np.float32))
        files["trajectory"] = out / "trajectory.npy"
    return files
