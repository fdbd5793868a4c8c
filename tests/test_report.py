"""`ddm-train report`: on the demo spec, the DDK model's metrics after its CPU budget are reported
next to GDK's (issue 5's acceptance), reruns reuse the models, and the shipped eval spec is sized."""

import json
import math
import re
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from PIL import Image
from typer.testing import CliRunner

from data_specs import SPECS_DIR, load_spec
from pipeline.cli import app as pipeline_app
from pipeline.sources import hashed_split
from trainer.cli import app as trainer_app
from trainer.tables import PAPER_SCALES

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
STEPS = 20


def _demo_spec(tmp: Path) -> Path:
    """The shipped demo spec with smaller sizes (24 shapes of 128 points, 4 in the test split)."""
    text = (SPECS_DIR / "demo.toml").read_text()
    for old, new in (('output = "runs/demo"', f'output = "{tmp / "out"}"'),
                     ("count = 96", "count = 24\nsplit_fractions = [0.6, 0.1, 0.3]"),
                     ("n_points = 512", "n_points = 128"), ("n_vertices = 512", "n_vertices = 128"),
                     ("average_steps = 400", "average_steps = 60"), ("prior_steps = 1000", "prior_steps = 50")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "demo.toml"
    path.write_text(text)
    return path


def _report(spec: Path, out: Path, *extra):
    return runner.invoke(trainer_app, ["report", str(spec), "--output", str(out), "--max-steps", str(STEPS),
                                       "--device", "cpu", "--emd", "exact", *map(str, extra)])


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    spec = _demo_spec(tmp)
    pre = runner.invoke(pipeline_app, ["precompute", str(spec), "--device", "cpu"])
    assert pre.exit_code == 0, pre.output
    result = _report(spec, tmp / "report")
    assert result.exit_code == 0, result.output
    return spec, tmp / "report", result.output


@pytest.mark.slow
def test_ddk_metrics_are_reported_next_to_gdk(report):
    spec, out, _ = report
    data = json.loads((out / "metrics.json").read_text())
    n_test = data["data"]["splits"]["test"]
    assert n_test == data["data"]["n_references"] >= 2
    assert set(data["kernels"]) == {"ddk", "gdk"}
    demo = load_spec(spec)
    for kernel, nfe in (("ddk", demo.sample.steps or demo.ddk.n_frames - 1), ("gdk", 100)):  # [sample].steps
        k = data["kernels"][kernel]
        for key, _, _ in PAPER_SCALES:
            assert math.isfinite(k["metrics"][key]), (kernel, key, k["metrics"][key])
        assert k["metrics"]["protocol"]["n_samples"] == k["metrics"]["protocol"]["n_references"] == n_test
        assert k["sampling"]["nfe_per_shape"] == k["sampling"]["sampling_steps"] == nfe
        assert k["sampling"]["seconds_per_shape"] > 0 and k["train"]["wall_seconds"] > 0
        assert k["train"]["budget"]["max_steps"] == STEPS
    # one budget: everything but the kernel is the same
    ddk_budget, gdk_budget = data["kernels"]["ddk"]["train"]["budget"], data["kernels"]["gdk"]["train"]["budget"]
    # (the DDK step sampling does not apply to GDK, nor the DDPM step count to DDK)
    demo_train = load_spec(spec).train
    assert ddk_budget.pop("step_sampling") == demo_train.step_sampling  # as demo.toml
    assert ddk_budget.pop("target") == demo_train.target
    assert ddk_budget.pop("chamfer_weight") == demo_train.chamfer_weight
    assert ddk_budget.pop("inputs") == demo_train.inputs
    assert gdk_budget == {**ddk_budget, "gdk_steps": gdk_budget["gdk_steps"]}
    # the yardstick row: training shapes replayed as samples, against the same references
    assert data["replayed"]["n"] >= 1 and math.isfinite(data["replayed"]["metrics"]["MMD-CD"])
    # ... a seeded random subset of the training split, not its first shapes (source order)
    from trainer.ceilings import replayed_training_shapes

    rows = data["replayed"]["rows"]
    n_train = data["data"]["splits"]["train"]
    assert len(rows) == data["replayed"]["n"] == min(n_test, n_train) < n_train
    assert rows == sorted(set(rows)) and 0 <= rows[0] and rows[-1] < n_train and rows != list(range(len(rows)))
    clouds, again = replayed_training_shapes(demo.trajectory_store, n_test, data["replayed"]["seed"])
    assert again.tolist() == rows and clouds.shape[0] == len(rows)
    assert replayed_training_shapes(demo.trajectory_store, n_test, data["replayed"]["seed"] + 1)[1].tolist() != rows

    md = (out / "report.md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| kernel"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in md.splitlines() if line.startswith(("| DDK |", "| GDK |"))}
    assert set(rows) == {"DDK", "GDK"}
    nfe = cols.index("NFE / shape")
    assert (rows["DDK"][nfe], rows["GDK"][nfe]) == (str(demo.sample.steps or demo.ddk.n_frames - 1), "100")
    mmd = cols.index("MMD-CD (x10^3)")
    assert float(rows["DDK"][mmd]) == pytest.approx(data["kernels"]["ddk"]["metrics"]["MMD-CD"] * 1e3, abs=0.006)
    for word in ("synthetic:primitives", "shape_bbox", "unit_bbox", f"{STEPS} steps", "seeds", f"step sampling {demo_train.step_sampling}", f"target {demo_train.target}",
                 f"set term {demo_train.chamfer_weight:g}", f"inputs {demo_train.inputs}"):
        assert word in md, word

    for png in ("samples_ddk.png", "samples_gdk.png", "reference.png", "loss.png"):
        with Image.open(out / png) as im:
            im.verify()
        with Image.open(out / png) as im:
            assert im.format == "PNG" and min(im.size) > 100

    git = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    expected = git.stdout.strip() if git.returncode == 0 else "unknown"
    assert data["commit"] == expected and (expected == "unknown" or re.fullmatch(r"[0-9a-f]{40}", expected))
    assert f"`{expected}`" in md


@pytest.mark.slow
def test_rerun_reuses_models_samples_and_metrics(report):
    spec, out, _ = report
    ckpt = out / "ddk" / "train" / "checkpoint.pt"
    before = (ckpt.stat().st_mtime_ns, json.loads((out / "metrics.json").read_text())["kernels"])
    again = _report(spec, out)
    assert again.exit_code == 0, again.output
    assert again.output.count("reusing") == 7  # 2 kernels x (model, samples, metrics) + the replayed metrics
    after = json.loads((out / "metrics.json").read_text())["kernels"]
    assert ckpt.stat().st_mtime_ns == before[0]
    assert after == before[1] and after["gdk"]["train"]["fit_runs"] == 1


@pytest.mark.slow
def test_other_budget_in_the_same_folder_is_refused(report):
    spec, out, _ = report
    result = _report(spec, out, "--seed", 3)
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert "another budget" in text and "seed 0 -> 3" in text


def test_missing_store_says_to_precompute(tmp_path):
    spec = _demo_spec(tmp_path)
    result = _report(spec, tmp_path / "r")
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert "does not exist" in text and f"make precompute SPEC={spec}" in text
    assert not (tmp_path / "r").exists()


def test_bad_evaluation_option_fails_before_training(tmp_path):
    spec = _demo_spec(tmp_path)
    for option, wrong, choice in (("--normalization", "unit", "shape_sphere"), ("--jsd-mode", "self", "dpm3d"),
                                  ("--emd", "sinkhorn", "approx")):
        result = _report(spec, tmp_path / "r", option, wrong)
        text = " ".join(result.output.replace("│", " ").split())
        assert result.exit_code == 2 and option in text and choice in text, text
        assert not (tmp_path / "r").exists()


def test_eval_spec_is_a_sized_pointcloud_experiment():
    spec = load_spec(SPECS_DIR / "eval_cpu.toml")
    assert spec.experiment.task == "pointcloud" and spec.source.is_synthetic
    assert spec.template.n_vertices == spec.normalize.n_points  # samples and references of one size
    assert spec.ddk.n_frames - 1 == 10  # the paper's 10 sampling steps
    family = spec.source.path.split(":", 1)[1]
    splits = Counter(hashed_split(f"{family}_{i:04d}", spec.experiment.seed, spec.source.split_fractions)
                     for i in range(spec.source.count))
    assert splits["test"] >= 16 and splits["train"] >= 3 * splits["test"], splits
    assert f"{splits['train']} train / {splits['val']} val / {splits['test']} test" in (SPECS_DIR / "eval_cpu.toml").read_text()


@pytest.mark.slow
def test_two_jobs_train_both_kernels_at_once_and_match_one_process(report, tmp_path):
    """`--jobs 2`: DDK and GDK trained by two child processes, then the report as usual; the
    models are bit for bit those of the one-process report (training is seeded per kernel)."""
    import torch

    spec, out, _ = report
    result = _report(spec, tmp_path / "r2", "--jobs", 2)
    assert result.exit_code == 0, result.output
    assert "training ddk and gdk in 2 processes" in " ".join(result.output.split())
    for kernel in ("ddk", "gdk"):
        assert (tmp_path / "r2" / kernel / "train" / "report_fit.log").stat().st_size > 0
        a = torch.load(out / kernel / "train" / "checkpoint.pt", weights_only=False)["model"]
        b = torch.load(tmp_path / "r2" / kernel / "train" / "checkpoint.pt", weights_only=False)["model"]
        assert all(torch.equal(a[k], b[k]) for k in a), kernel
    first = json.loads((out / "metrics.json").read_text())["kernels"]
    second = json.loads((tmp_path / "r2" / "metrics.json").read_text())["kernels"]
    for kernel in ("ddk", "gdk"):
        for key, _, _ in PAPER_SCALES:
            assert first[kernel]["metrics"][key] == second[kernel]["metrics"][key], (kernel, key)


def test_the_real_data_spec_trains_on_pottery_train_and_judges_on_its_test_split():
    spec = load_spec(SPECS_DIR / "pottery_cpu.toml")
    assert spec.experiment.task == "pointcloud" and spec.source.path.endswith("pointclouds/pottery")
    assert spec.template.n_vertices == spec.normalize.n_points == 1024  # the yardstick size
    assert spec.ddk.n_frames - 1 == 10
    assert spec.train.target == "data_end" and spec.train.kernel == "ddk"  # the generator recipe
    makefile = (ROOT / "Makefile").read_text()
    assert "REAL_SPEC ?= data_specs/specs/pottery_cpu.toml" in makefile and "--jobs 2" in makefile


@pytest.mark.slow
def test_a_report_killed_during_the_prior_fit_fits_it_on_rerun(report, tmp_path):
    # staged: the last checkpoint is written before the prior fit; a rerun must not reuse it as done
    import shutil

    import torch

    from trainer.checkpoint import load_checkpoint, save_checkpoint

    spec, out, _ = report
    copy = tmp_path / "report"
    shutil.copytree(out, copy)
    ckpt_path = copy / "ddk" / "train" / "checkpoint.pt"
    ckpt = load_checkpoint(ckpt_path)
    assert ckpt.get("prior_fit") is not None
    del ckpt["prior_fit"]
    save_checkpoint(ckpt_path, {k: v for k, v in ckpt.items() if k not in ("format", "schema_version")})
    result = _report(spec, copy)
    assert result.exit_code == 0, result.output
    # (its metrics may be reused: a refit that ends in the same prior draws the same samples)
    assert f"report: ddk: reusing {ckpt_path}" not in result.output and "flow prior fitted" in result.output
    again = torch.load(ckpt_path, weights_only=True)
    assert again["prior_fit"] is not None and again["step"] == ckpt["step"]


def test_markdown_and_terminal_tables_are_one_table():
    """report.md's table and the terminal's transposed one come from the same rows (the terminal
    one is no longer parsed back out of the Markdown), with the JSD grid in its header."""
    from rich.console import Console

    from trainer.report_text import render_table, rich_table

    metrics = {"MMD-CD": 0.0123, "COV-CD": 0.25, "1-NNA-CD": 0.9, "MMD-EMD": float("nan"), "COV-EMD": None,
               "1-NNA-EMD": None, "JSD": 0.2}
    kernel = {"metrics": metrics, "sampling": {"sampling_steps": 1, "nfe_per_shape": 1, "seconds_per_shape": 0.0161},
              "train": {"wall_seconds": 2545.4}}
    report = {"kernels": {"ddk": kernel, "gdk": {**kernel, "metrics": {**metrics, "COV-CD": 0.5}}},
              "replayed": {"n": 7, "metrics": metrics}, "evaluation": {"jsd_mode": "dpm3d"},
              "data": {"n_references": 7, "reference_split": "test"}}
    md = render_table(report).splitlines()
    assert "JSD dpm3d (x10^2)" in md[0] and len(md) == 5
    assert md[2].startswith("| DDK | 12.30 | 25.00 | 90.00 | n/a | n/a | n/a | 20.00 | 1 | 1 | 0.016 | 2545 |")
    assert md[3].split(" | ")[2] == "50.00" and md[4].startswith("| 7 training shapes replayed")
    console = Console(record=True, width=200)
    console.print(rich_table(report))
    text = console.export_text()
    for cell in ("DDK vs GDK on 7 test shapes", "JSD dpm3d (x10^2)", "12.30", "50.00", "2545", "0.016"):
        assert cell in text


def test_the_report_names_each_models_pathway_where_they_differ():
    """The basis pathway is DDK-only (GDK's points are not template vertices): the budget line says so."""
    from trainer.report_text import _pathways

    def kernel(pathway, codes="encoder"):
        return {"train": {"budget": {"latent_pathway": pathway, "latent_codes": codes}}}

    assert _pathways(kernel("film"), kernel("film")) == "film"
    assert _pathways(kernel("basis"), kernel("film")).startswith("DDK basis, GDK film")
    assert _pathways(kernel("basis", "projection"), kernel("film")).startswith("DDK basis with projection codes, GDK film")
