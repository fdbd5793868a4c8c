"""Fit, resume, DDP and sampling on small stores (CPU, tiny model)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import chamfer
from typer.testing import CliRunner

from data_specs import mock_trajectory_store
from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from trainer.cli import app
from trainer.sample import load_network, sample
from trainer.schedules import PaperStep, rule_from_checkpoint
from trainer.train import FitOptions, evaluate_pairs, fit

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("mock") / "s.zarr"
    mock_trajectory_store(path, n_shapes=8, steps=10, interval=2, n_points=256)
    return path


def _opts(store, out, **kw):
    base = dict(stores=(str(store),), output=str(out), batch_size=8, max_steps=60, lr=1e-3, beta=1e-6,
                log_every=10, checkpoint_every=20, device="cpu")
    base.update(kw)
    return FitOptions(**base)


@pytest.fixture(scope="module")
def trained(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    result = fit(_opts(store, out))
    return result, out


def test_fit_beats_identity_and_writes_outputs(trained, store):
    result, out = trained
    net, ckpt = load_network(result.checkpoint, torch.device("cpu"))
    scores = evaluate_pairs(net, [store], rule_from_checkpoint(ckpt), split="train")
    assert scores["model"] < 0.85 * scores["identity"], scores
    assert (out / "loss.png").stat().st_size > 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 6


def test_sampling_lands_closer_to_training_shapes_than_template(trained, store):
    import zarr

    result, _ = trained
    g = zarr.open_group(str(store), mode="r")
    targets = np.asarray(g["target_points"][:])
    template = np.asarray(g["template_vertices"][:])
    out = sample(result.checkpoint, n=4, seed=0)
    assert out.samples.shape == (4, 256, 3) and len(out.times) == 6
    nearest = lambda x: min(chamfer(x, t) for t in targets)  # noqa: E731
    assert np.mean([nearest(s) for s in out.samples]) < nearest(template)


@pytest.mark.slow
@pytest.mark.parametrize("step_sampling", ["uniform", "motion"])
def test_resume_equals_uninterrupted(store, tmp_path, step_sampling):
    kw = dict(max_steps=40, checkpoint_every=10, step_sampling=step_sampling)
    straight = fit(_opts(store, tmp_path / "a", **kw))
    # an epoch is 5 batches of 8 pairs (10 with motion): step 17 stops mid-epoch
    fit(_opts(store, tmp_path / "b", stop_at=17, **kw))
    resumed = fit(_opts(store, tmp_path / "b", resume=True, **kw))
    assert resumed.steps == 40
    a = torch.load(straight.checkpoint, weights_only=False)["model"]
    b = torch.load(resumed.checkpoint, weights_only=False)["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("kernel,conditioning,prior,chamfer_weight", [
    ("ddk", "latent", "normal", 0.0), ("ddk", "latent", "flow", 1.0), ("gdk", "latent", "normal", 0.0), ("gdk", "none", "normal", 0.0)])
@pytest.mark.slow
def test_resume_is_bit_identical_for_every_kernel_and_conditioning(store, tmp_path, kernel, conditioning, prior,
                                                                   chamfer_weight):
    """z is drawn from a generator the checkpoint stores (not the global RNG, which the DataLoader
    iterator created on resume also draws from): a latent model resumes bit for bit too."""
    kw = dict(max_steps=24, checkpoint_every=8, kernel=kernel, conditioning=conditioning, prior=prior, latent_dim=8,
              chamfer_weight=chamfer_weight)
    straight = fit(_opts(store, tmp_path / "a", **kw))
    fit(_opts(store, tmp_path / "b", stop_at=11, **kw))
    torch.rand(5)  # a caller that draws from the global RNG between runs changes nothing
    resumed = fit(_opts(store, tmp_path / "b", resume=True, **kw))
    a = torch.load(straight.checkpoint, weights_only=False)["model"]
    b = torch.load(resumed.checkpoint, weights_only=False)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resume_equals_uninterrupted_with_the_generator_recipe(store, tmp_path):
    """Data-end target, template step sampling, warm-up, clipping and the weights' average: a resumed
    run ends bit for bit where an uninterrupted one does, EMA included, and samples with the EMA."""
    kw = dict(max_steps=18, checkpoint_every=6, target="data_end", step_sampling="template", warmup_steps=4,
              grad_clip=0.5, ema_decay=0.9)
    straight = fit(_opts(store, tmp_path / "a", **kw))
    fit(_opts(store, tmp_path / "b", stop_at=8, **kw))
    resumed = fit(_opts(store, tmp_path / "b", resume=True, **kw))
    a = torch.load(straight.checkpoint, weights_only=False)
    b = torch.load(resumed.checkpoint, weights_only=False)
    for key in ("model", "ema"):
        assert a[key].keys() == b[key].keys()
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), (key, k)
    assert a["step_rule"]["kind"] == "ddk_data_end" and a["step_rule"] == b["step_rule"]
    assert not all(torch.equal(a["ema"][k], a["model"][k]) for k in a["model"])  # the average is not the last weights
    ema_net, _ = load_network(straight.checkpoint, torch.device("cpu"))
    assert all(torch.equal(v, a["ema"][k]) for k, v in ema_net.state_dict().items())
    scores = evaluate_pairs(ema_net, [store], rule_from_checkpoint(a), split="train")
    assert scores["model"] < scores["identity"], scores


def test_resume_cuts_the_log_back_to_its_checkpoint(store, tmp_path):
    """A run killed after logging past its last checkpoint redoes those steps on resume: the log
    keeps each step once, in order, as an uninterrupted run writes it."""
    import json

    kw = dict(max_steps=12, checkpoint_every=4, log_every=2)
    fit(_opts(store, tmp_path / "a", **kw))
    fit(_opts(store, tmp_path / "b", stop_at=4, **kw))
    log = tmp_path / "b" / "metrics.jsonl"
    with log.open("a") as f:  # what the killed run logged after its checkpoint, and a line cut by the kill
        f.write(json.dumps({"step": 6, "loss": 9.0}) + "\n" + '{"step": 2')
    fit(_opts(store, tmp_path / "b", resume=True, **kw))
    steps = lambda p: [json.loads(line)["step"] for line in p.read_text().splitlines()]  # noqa: E731
    assert steps(log) == steps(tmp_path / "a" / "metrics.jsonl") == [2, 4, 6, 8, 10, 12]
    assert all(json.loads(line)["loss"] != 9.0 for line in log.read_text().splitlines())


def test_other_model_size_or_schema_is_refused(trained, store, tmp_path):
    result, out = trained
    with pytest.raises(CheckpointError, match=r"model differs.*size 'tiny', requested 'small'"):
        fit(_opts(store, out, model_size="small", resume=True))
    ckpt = torch.load(result.checkpoint, weights_only=False)
    ckpt.pop("format")
    ckpt["schema_version"] = 99
    bad = tmp_path / "old.pt"
    save_checkpoint(bad, ckpt)
    payload = torch.load(bad, weights_only=False)
    payload["schema_version"] = 99
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match="schema version 99"):
        load_checkpoint(bad)
    cli = runner.invoke(app, ["sample", str(bad)])
    assert cli.exit_code == 2 and "schema version 99" in cli.output


def test_sample_cli_writes_files(trained, tmp_path):
    result, _ = trained
    cli = runner.invoke(app, ["sample", str(result.checkpoint), "--n", "3", "--trajectory", "--output", str(tmp_path / "s"),
                              "--device", "cpu"])
    assert cli.exit_code == 0, cli.output
    assert np.load(tmp_path / "s" / "samples.npy").shape == (3, 256, 3)
    assert np.load(tmp_path / "s" / "trajectory.npy").shape == (3, 6, 256, 3)
    assert len(list((tmp_path / "s" / "shapes").glob("*.ply"))) == 3
    from PIL import Image

    assert Image.open(tmp_path / "s" / "samples.png").size[0] > 100


def test_gdk_baseline_is_one_flag(store, tmp_path):
    result = fit(_opts(store, tmp_path / "g", kernel="gdk", max_steps=4, gdk_steps=10))
    out = sample(result.checkpoint, n=2, seed=0)
    assert out.samples.shape == (2, 256, 3) and np.isfinite(out.samples).all()
    assert len(out.times) == 11  # 10 ancestral steps
    # on a mesh template the GDK samples are still point clouds: no faces that would index them
    ckpt = torch.load(result.checkpoint, weights_only=False)
    ckpt["template_faces"] = torch.tensor([[0, 1, 2], [1, 2, 3]])
    torch.save(ckpt, result.checkpoint)
    assert sample(result.checkpoint, n=1, seed=0).faces.shape == (0, 3)


def test_latent_mode_trains_and_samples_from_prior(store, tmp_path):
    result = fit(_opts(store, tmp_path / "z", conditioning="latent", prior="flow", max_steps=4))
    out = sample(result.checkpoint, n=3, seed=1)
    other = sample(result.checkpoint, n=3, seed=2)
    assert out.samples.shape == (3, 256, 3) and not np.array_equal(out.samples, other.samples)


@pytest.mark.slow
def test_torchrun_two_ranks_agree(store, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'[train]\nstores = ["{store}"]\nbatch_size = 4\nmax_steps = 6\nlog_every = 2\n'
                    f'checkpoint_every = 6\nlr = 1e-3\noutput = "{tmp_path / "ddp"}"\n')
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "trainer", "fit", str(spec), "--device", "cpu"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    text = " ".join((out.stdout + out.stderr).split())
    assert "all 2 ranks agree on weights" in text
    ckpt = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=False)
    # each rank's own stream position, for --resume with the same 2 processes
    assert len(ckpt["positions"]) == 2 and all(len(p) == 2 for p in ckpt["positions"])


def _words(output: str) -> str:
    """CLI output as single-spaced words, rich's box characters dropped (an error box wraps lines)."""
    return " ".join(output.replace("│", " ").split())


def test_bad_override_is_a_clear_error(store, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'[train]\nstores = ["{store}"]\noutput = "{tmp_path / "o"}"\n')
    cli = runner.invoke(app, ["fit", str(spec), "--model-size", "huge", "--device", "cpu"])
    # a choice is checked by the command line itself, before the spec is read: the allowed values named
    assert cli.exit_code == 2 and "'huge' is not one of 'tiny', 'small', 'paper'" in _words(cli.output)
    cli = runner.invoke(app, ["fit", str(spec), "--store", str(tmp_path / "missing.zarr"), "--device", "cpu"])
    assert cli.exit_code == 2 and "no trajectory store here" in cli.output


def test_score_cli_compares_with_identity(trained, store):
    result, _ = trained
    cli = runner.invoke(app, ["score", str(result.checkpoint), str(store), "--split", "all"])
    assert cli.exit_code == 0, cli.output
    ratio = float(cli.output.split("ratio")[1].split()[0])
    assert ratio < 0.85


def test_motion_step_sampling_from_the_command_line(store, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'[train]\nstores = ["{store}"]\nbatch_size = 4\nmax_steps = 3\nlog_every = 1\n'
                    f'lr = 1e-3\noutput = "{tmp_path / "m"}"\n')
    cli = runner.invoke(app, ["fit", str(spec), "--step-sampling", "motion", "--latent-dim", "8", "--kl-weight", "0.5",
                              "--conditioning", "latent", "--device", "cpu"])
    assert cli.exit_code == 0, cli.output
    ckpt = torch.load(tmp_path / "m" / "checkpoint.pt", weights_only=False)
    assert (ckpt["train"]["step_sampling"], ckpt["train"]["latent_dim"], ckpt["train"]["kl_weight"]) == ("motion", 8, 0.5)
    # the mock store's steps all move alike, so each is visited twice: twice the uniform epoch
    words = " ".join(cli.output.split())
    pairs = int(words.split(" training pairs per epoch")[0].split()[-1])
    assert pairs == 2 * 8 * 5, words
    bad = runner.invoke(app, ["fit", str(spec), "--step-sampling", "often", "--device", "cpu"])
    assert bad.exit_code == 2 and "'often' is not one of 'uniform', 'motion'" in _words(bad.output)
    other = runner.invoke(app, ["fit", str(spec), "--step-sampling", "uniform", "--latent-dim", "8", "--kl-weight", "0.5",
                                "--conditioning", "latent", "--max-steps", "6", "--resume", "--device", "cpu"])
    assert other.exit_code == 2 and "trained with step_sampling 'motion'" in other.output


def test_loss_weights_each_pair():
    """_loss averages the per-pair squared error times the pair's weight (here 2 and 0)."""
    from trainer.train import _loss, build_network

    torch.manual_seed(0)
    opts = FitOptions(stores=("unused",), output="unused", beta=0.0, device="cpu")
    net = build_network(opts)
    rule = PaperStep(torch.zeros(16, 3), [0, 1, 2], 2, beta=0.0, scale=0.5)
    x_t = torch.randn(2, 16, 3)
    x_prev = x_t + torch.randn(2, 16, 3) * 0.1
    batch = {"x_t": x_t, "x_prev": x_prev, "x_data": x_t, "t": torch.tensor([0.5, 1.0]), "weight": torch.tensor([2.0, 0.0])}
    gen = torch.Generator().manual_seed(0)
    loss, recon, kl, identity = _loss(net, rule, batch, opts, gen)
    with torch.no_grad():
        pred = x_t + 0.5 * net(x_t, batch["t"])[0]
    first = ((pred[0] - x_prev[0]) ** 2).sum(-1).mean() / 0.25
    assert float(recon) == pytest.approx(float(first) * 2 / 2, rel=1e-5)  # (2 * L0 + 0 * L1) / 2
    assert float(identity) == pytest.approx(float(((x_t[0] - x_prev[0]) ** 2).sum(-1).mean() / 0.25), rel=1e-5)


def test_fit_refuses_to_replace_a_finished_run(trained, store, tmp_path):
    result, out = trained
    before = result.checkpoint.read_bytes()
    log = (out / "metrics.jsonl").read_text()
    with pytest.raises(CheckpointError, match=r"already there; pass --resume .* --overwrite"):
        fit(_opts(store, out, max_steps=5))
    assert result.checkpoint.read_bytes() == before and (out / "metrics.jsonl").read_text() == log
    # --overwrite replaces it
    other = tmp_path / "copy"
    other.mkdir()
    (other / "checkpoint.pt").write_bytes(before)
    replaced = fit(_opts(store, other, max_steps=5, log_every=5, checkpoint_every=5, overwrite=True))
    assert load_checkpoint(replaced.checkpoint)["step"] == 5


def test_fit_refuses_an_incomplete_store_unless_allowed(tmp_path):
    import zarr

    from data_specs import StoreError

    path = tmp_path / "half.zarr"
    mock_trajectory_store(path, n_shapes=6, steps=10, interval=2, n_points=64)
    zarr.open_group(str(path), mode="r+")["complete"][3:] = False  # a killed ddk: 3 of 6 shapes
    with pytest.raises(StoreError, match=r"only 3 of 6 shapes are complete.*--allow-incomplete"):
        fit(_opts(path, tmp_path / "a", max_steps=2))
    assert not (tmp_path / "a" / "checkpoint.pt").exists()
    done = fit(_opts(path, tmp_path / "b", max_steps=2, batch_size=4, allow_incomplete=True))
    assert done.steps == 2


def test_resume_on_a_store_rebuilt_from_other_inputs_is_refused(tmp_path):
    """Same spec, same shape count, but one source mesh edited and the store rebuilt: resuming would
    mix two datasets in one run, so it is refused naming the cause."""
    import zarr

    path = tmp_path / "s.zarr"
    mock_trajectory_store(path, n_shapes=4, steps=10, interval=2, n_points=64)
    out = tmp_path / "run"
    fit(_opts(path, out, max_steps=4, batch_size=4, checkpoint_every=2, stop_at=2))
    fit(_opts(path, out, max_steps=3, batch_size=4, checkpoint_every=2, resume=True))  # the same store resumes
    zarr.open_group(str(path), mode="r+")["source_sha256"][1] = "f" * 64  # shape 1's mesh changed
    with pytest.raises(CheckpointError, match=r"other shapes than the run was trained on.*--output"):
        fit(_opts(path, out, max_steps=4, batch_size=4, checkpoint_every=2, resume=True))


def test_resume_with_another_number_of_processes_is_refused(store, tmp_path):
    """Each rank resumes at its own stream position: a run of 2 DDP ranks resumed on 1 process (or
    the other way round) would replay the wrong batches, so it is refused naming both counts."""
    out = tmp_path / "run"
    fit(_opts(store, out, max_steps=4, checkpoint_every=2, stop_at=2))
    ckpt = load_checkpoint(out / "checkpoint.pt")
    ckpt["positions"] = ckpt["positions"] * 2  # what `torchrun --nproc_per_node 2` writes
    save_checkpoint(out / "checkpoint.pt", ckpt)
    with pytest.raises(CheckpointError, match=r"written by 2 ranks, resumed with 1.*same number of processes"):
        fit(_opts(store, out, max_steps=4, checkpoint_every=2, resume=True))


def test_resume_on_other_stores_and_oversized_batches_are_refused(store, tmp_path):
    out = tmp_path / "run"
    fit(_opts(store, out, max_steps=4, checkpoint_every=2, stop_at=2))
    bigger = tmp_path / "bigger.zarr"
    mock_trajectory_store(bigger, n_shapes=12, steps=10, interval=2, n_points=256)
    with pytest.raises(CheckpointError, match=r"pairs per epoch|other stores|other shapes"):
        fit(_opts(bigger, out, max_steps=4, resume=True))
    # an epoch of the mock store is 8 shapes x 5 pairs = 40 training pairs at most
    with pytest.raises(ValueError, match=r"batch size 4000 exceeds the \d+ training pairs"):
        fit(_opts(store, tmp_path / "big", batch_size=4000))


class _Payload:
    """Unpickling this runs `touch MARKER`: what a crafted checkpoint would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_carries_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "ran"
    bad = tmp_path / "checkpoint.pt"
    torch.save({"format": "ddm.checkpoint.v1", "payload": _Payload(marker)}, bad)
    with pytest.raises(CheckpointError, match="refused, since loading it would run its code"):
        load_checkpoint(bad)
    assert not marker.exists()


def test_the_checkpoint_carries_the_specs_sampling_steps(store, tmp_path):
    done = fit(_opts(store, tmp_path / "r", max_steps=4, checkpoint_every=4, log_every=4, sample_steps=2,
                     target="data_end"))
    assert load_checkpoint(done.checkpoint)["sample_steps"] == 2
    assert len(sample(done.checkpoint, n=2).times) == 3  # the default: 2 steps, start included
    assert len(sample(done.checkpoint, n=2, steps=0).times) == 6  # every trained frame


def test_a_non_finite_loss_is_one_line_and_writes_no_checkpoint(store, tmp_path):
    spec = tmp_path / "spec.toml"
    out = tmp_path / "nan"
    spec.write_text(f'[train]\nstores = ["{store}"]\nbatch_size = 4\nmax_steps = 20\nlog_every = 1\n'
                    f'checkpoint_every = 1000\nlr = 1e30\noutput = "{out}"\n')
    cli = runner.invoke(app, ["fit", str(spec), "--device", "cpu"])
    assert cli.exit_code == 2, cli.output
    assert "non-finite loss at step" in cli.output and "Traceback" not in cli.output
    assert not (out / "checkpoint.pt").exists()


def test_every_train_field_is_a_fit_option_that_reaches_the_run(tmp_path, monkeypatch):
    """The fit command's options are the FitOptions fields by name (one list: the dataclass); each
    given option lands in the run's options, each omitted one keeps the spec's value."""
    import dataclasses
    import inspect

    import trainer.train as train_module
    from data_specs import SPECS_DIR
    from trainer import cli
    from trainer.train import FitOptions

    params = set(inspect.signature(cli.fit).parameters)
    fields = {f.name for f in dataclasses.fields(FitOptions)}
    assert fields - params == {"stores", "sample_steps"}  # from --store / the spec's [sample]
    seen = {}
    monkeypatch.setattr(train_module, "fit", lambda opts, console=None: seen.setdefault("opts", opts))
    spec = SPECS_DIR / "demo.toml"
    result = CliRunner().invoke(cli.app, ["fit", str(spec), "--output", str(tmp_path / "o"), "--gdk-steps", "37",
                                          "--prior-hidden", "48", "--lr", "0.0123", "--stop-at", "5", "--kernel", "gdk"])
    assert result.exit_code == 0, result.output
    opts = seen["opts"]
    assert (opts.gdk_steps, opts.prior_hidden, opts.lr, opts.stop_at, opts.kernel) == (37, 48, 0.0123, 5, "gdk")
    assert opts.max_steps == 900 and opts.latent_schedule == "staged"  # the spec's, not overridden


def test_basis_pathway_starts_at_the_data_ends_principal_directions_and_samples(store, tmp_path):
    """The basis is initialised from the training data ends (before any step it equals
    the principal directions of them), trains, resumes and samples; GDK falls back to FiLM."""
    from data_specs import TrajectoryStore
    from trainer.shape_basis import fit_shape_basis

    kw = dict(conditioning="latent", latent_dim=4, target="data_end", latent_pathway="basis", inputs="sampler")
    first = fit(_opts(store, tmp_path / "b0", max_steps=1, lr=1e-12, **kw))
    ckpt = load_checkpoint(first.checkpoint)
    trajectories = TrajectoryStore(store)
    expected = fit_shape_basis(trajectories.data_ends(trajectories.shapes("train")),
                               trajectories.template_vertices, 4).directions(ckpt["step_rule"]["scale"])
    weight = ckpt["model"]["regressor.basis.weight"]
    assert torch.allclose(weight[:, :, :expected.shape[0]].permute(2, 0, 1), expected, atol=1e-5)
    result = fit(_opts(store, tmp_path / "b", max_steps=6, **kw))
    assert sample(result.checkpoint, n=2, seed=0).samples.shape == (2, 256, 3)
    gdk = fit(_opts(store, tmp_path / "g", max_steps=2, kernel="gdk", **kw))
    assert load_checkpoint(gdk.checkpoint)["model_config"]["latent_pathway"] == "film"


def test_projection_codes_are_the_data_ends_coefficients_and_the_prior_fits_them(tmp_path):
    """latent_codes 'projection': a training shape's code is its data end's standardised
    coefficients on the basis (set from the store before the first step and kept through
    training), the staged prior is fitted to those codes, the model reconstructs from data ends,
    resumes bit for bit, and GDK falls back to the PointNet encoder."""
    from data_specs import TrajectoryStore
    from trainer.shape_basis import fit_shape_basis

    store = tmp_path / "axes.zarr"
    mock_trajectory_store(store, n_shapes=8, steps=10, interval=2, n_points=128, shared_directions=True)
    kw = dict(conditioning="latent", latent_dim=3, target="data_end", latent_pathway="basis", inputs="sampler",
              latent_codes="projection", prior="flow", latent_schedule="staged", prior_steps=30,
              max_steps=16, checkpoint_every=8, lr=3e-3)
    straight = fit(_opts(store, tmp_path / "a", **kw))
    fit(_opts(store, tmp_path / "b", stop_at=9, **kw))
    resumed = fit(_opts(store, tmp_path / "b", resume=True, **kw))
    a = torch.load(straight.checkpoint, weights_only=False)
    b = torch.load(resumed.checkpoint, weights_only=False)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])

    trajectories = TrajectoryStore(store)
    ends = trajectories.data_ends(trajectories.shapes("train"))
    expected = fit_shape_basis(ends, trajectories.template_vertices, 3).coefficients(torch.from_numpy(ends).double())
    net, _ = load_network(straight.checkpoint, torch.device("cpu"))
    assert net.code_input == "x_end" and "encoder.point_mlp.0.weight" not in a["model"]
    mu, logvar = net.encoder(torch.from_numpy(ends))
    assert torch.allclose(mu.double(), expected, atol=1e-4)  # fixed by the basis, not trained away
    initial = torch.full((3,), 2 * float(np.log(0.1)))  # DataEndProjection's initial width
    assert not torch.allclose(net.encoder.logvar, initial, atol=1e-3)  # the width is learned
    assert a["prior_fit"]["ema" if a.get("ema") else "model"]["shapes"] == len(ends)
    # the flow's affine map is the codes' spread: mean 0 and variance (S-1)/S (standardised with
    # Bessel's correction, spread without) plus the posterior's own variance
    spread = torch.sqrt((len(ends) - 1) / len(ends) + logvar.exp().mean(0))
    assert torch.allclose(net.prior.loc, torch.zeros(3), atol=1e-4)
    assert torch.allclose(net.prior.log_scale.exp(), spread, atol=1e-3)
    recon = sample(straight.checkpoint, n=len(ends), condition=ends, seed=0).samples
    assert recon.shape == ends.shape and np.isfinite(recon).all()
    with pytest.raises(ValueError, match="data ends"):
        sample(straight.checkpoint, n=2, condition=trajectories.targets(trajectories.shapes("train"))[:2, :64])
    gdk = fit(_opts(store, tmp_path / "g", **{**kw, "max_steps": 2, "kernel": "gdk", "latent_schedule": "joint"}))
    assert load_checkpoint(gdk.checkpoint)["model_config"]["latent_codes"] == "encoder"


def test_projection_codes_need_the_basis_pathway():
    from data_specs import SpecError

    with pytest.raises(SpecError, match="latent_codes"):
        FitOptions(stores=("s",), output="o", conditioning="latent", latent_codes="projection").check("[train]")
