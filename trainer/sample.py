"""`ddm-train sample`: paper Algorithm 3, x_{t-1} = phi(x_t + eps, t), from the stored template.

The checkpoint carries the template, its faces and the trained frame times, so sampling needs
no store.  A GDK checkpoint samples by DDPM ancestral steps from Gaussian noise instead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .gdk import GaussianSchedule
from .model import ModelConfig
from .network import DDMNetwork


@dataclass
class SampleResult:
    samples: np.ndarray  # (n, V, 3)
    trajectory: np.ndarray | None  # (n, S + 1, V, 3): the template first, the sample last
    times: list[int]  # diffusion times visited, template time first
    seconds: float
    faces: np.ndarray  # (F, 3), empty for point clouds
    task: str = ""  # the store's task: "pointcloud", "mesh" or "face"


def load_network(checkpoint: str | Path, device: torch.device) -> tuple[DDMNetwork, dict]:
    ckpt = load_checkpoint(checkpoint)
    net = DDMNetwork(ModelConfig.from_dict(ckpt["model_config"]), ckpt.get("prior", "normal"))
    net.load_state_dict(ckpt["model"])
    return net.to(device).eval(), ckpt


def step_indices(n_frames: int, steps: int) -> list[int]:
    """Frame indices visited from the template (K-1) to the data end (0); `steps` = 0 means all."""
    if steps <= 0 or steps >= n_frames - 1:
        return list(range(n_frames - 1, -1, -1))
    return sorted({int(round(v)) for v in np.linspace(n_frames - 1, 0, steps + 1)}, reverse=True)


def reverse_ddk(net: DDMNetwork, x: torch.Tensor, times: list[float], beta: float, z: torch.Tensor | None,
                generator: torch.Generator) -> list[torch.Tensor]:
    """Paper Alg. 3 from x (B, V, 3): x <- phi(x + eps, t) for each normalised time t in `times`
    (template end first), eps ~ N(0, beta I).  Returns every state, x first ((len(times) + 1) x (B, V, 3))."""
    path = [x]
    for t in times:
        x_in = x + torch.randn(x.shape, generator=generator).to(x.device) * beta**0.5
        x = net.step(x_in, torch.full((x.shape[0],), t, device=x.device), z)
        path.append(x)
    return path


@torch.no_grad()
def sample(checkpoint: str | Path, n: int = 16, steps: int = 0, seed: int = 0, trajectory: bool = False,
           device: str | torch.device = "cpu", condition: np.ndarray | None = None, beta: float | None = None,
           batch_size: int = 32) -> SampleResult:
    """Generate n shapes. `condition` (n, M, 3): reconstruct these shapes through the encoder (latent mode)."""
    device = torch.device(device)
    net, ckpt = load_network(checkpoint, device)
    gen = torch.Generator().manual_seed(seed)
    beta = ckpt["train"]["beta"] if beta is None or beta < 0 else beta
    # GDK samples are point clouds of the target size: the template's faces do not index them
    faces = np.empty((0, 3), np.int64) if ckpt["kernel"] == "gdk" else ckpt["template_faces"].numpy()
    template = ckpt["template_vertices"].to(device)
    times_all = ckpt["frame_times"]
    T = float(ckpt["steps"])
    out, trajs = [], []
    t0 = time.perf_counter()
    if ckpt["kernel"] == "gdk":
        schedule = GaussianSchedule(steps=ckpt["gdk_steps"])
        visited = list(range(schedule.steps, -1, -1))
    else:
        ks = step_indices(len(times_all), steps)
        visited = [times_all[k] for k in ks]
    for start in range(0, n, batch_size):
        b = min(batch_size, n - start)
        z = None
        if net.latent:
            if condition is not None:
                z = net.encode(torch.as_tensor(condition[start:start + b], dtype=torch.float32, device=device), sample=False)[0]
            else:
                z = net.prior.sample(b, generator=gen).to(device)
        if ckpt["kernel"] == "gdk":
            x = torch.randn((b, ckpt["n_target_points"], 3), generator=gen).to(device)
            path = [x]
            for ti in range(schedule.steps - 1, -1, -1):
                t = torch.full((b,), (ti + 1) / schedule.steps, device=device)
                eps_pred = net.regressor(x, t, z)
                x = schedule.reverse_step(x, ti, eps_pred, torch.randn(x.shape, generator=gen).to(device))
                path.append(x)
        else:
            x0 = template.unsqueeze(0).expand(b, -1, -1).clone()
            path = reverse_ddk(net, x0, [times_all[k] / T for k in ks[:-1]], beta, z, gen)
            x = path[-1]
        out.append(x.cpu().numpy())
        if trajectory:
            trajs.append(torch.stack(path, 1).cpu().numpy())
    seconds = time.perf_counter() - t0
    return SampleResult(np.concatenate(out), np.concatenate(trajs) if trajectory else None, visited, seconds, faces,
                        ckpt.get("task", ""))


def write_animations(result: SampleResult, out_dir: str | Path, count: int, max_frames: int = 0,
                     view: tuple[float, float] | None = None, progress=None) -> list[Path]:
    """animation/sample_XXXX/ (frame_XXXX.obj for meshes, animation.gif) for the first `count` samples.

    The trajectory must have been kept (`sample(..., trajectory=True)`).  `view` (elevation,
    azimuth) in degrees; None picks the task's default.  Returns the sample folders.
    """
    from .animation import DEFAULT_VIEW, DEFAULT_VIEWS, AnimationStyle, write_animation

    if result.trajectory is None:
        raise ValueError("animations need the trajectory: sample with trajectory=True")
    style = AnimationStyle(view=view or DEFAULT_VIEWS.get(result.task, DEFAULT_VIEW), max_frames=max_frames)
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
