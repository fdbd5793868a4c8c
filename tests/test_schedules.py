"""Step rules (trainer.schedules), diffusers-style: round trips, hand-computed steps, a pinned loop."""

import math

import numpy as np
import pytest
import torch

from trainer.gdk import GaussianSchedule
from trainer.schedules import (DataEndStep, GaussianStep, PaperStep, ReverseStep, build_rule, remaining_distance,
                               rule_from_checkpoint, step_indices)


def _self_similar_trajectory(x0: torch.Tensor, template: torch.Tensor, K: int) -> torch.Tensor:
    """(K, V, 3) frames x_k = x0 + c_k (template - x0) with c_k = (k / (K-1))^2: frame 0 is x0, frame
    K-1 the template, and every frame lies on the straight line between them."""
    c = torch.tensor([(k / (K - 1)) ** 2 for k in range(K)])
    return x0 + c.view(-1, 1, 1) * (template - x0)


def test_step_indices():
    assert step_indices(11, 0) == list(range(10, -1, -1))
    assert step_indices(11, 5) == [10, 8, 6, 4, 2, 0]
    assert step_indices(11, 1) == [10, 0]


def test_paper_step_with_the_exact_offset_lands_on_the_previous_frame():
    gen = torch.Generator().manual_seed(0)
    x_t, x_prev = torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    rule = PaperStep(torch.zeros(5, 3), [0, 10, 20], 20, beta=0.0, scale=0.25)
    out = rule.reverse_step(x_t, ReverseStep(2, 1, 1.0), lambda x, t: (x_prev - x) / 0.25, gen)
    assert torch.allclose(out, x_prev, atol=1e-6)
    inp = rule.training_input({"x_t": x_t, "x_prev": x_prev, "t": torch.ones(2)}, gen)
    # a zero output scores the identity loss, by hand: |x_t - x_prev|^2 summed over xyz, mean over points / s^2
    by_hand = ((x_t - x_prev) ** 2).sum(-1).mean(-1) / 0.0625
    assert torch.allclose(rule.loss(torch.zeros_like(x_t), inp), by_hand, rtol=1e-6)
    assert torch.allclose(inp.identity, by_hand, rtol=1e-6)


def test_data_end_fraction_by_hand():
    rule = DataEndStep(torch.zeros(4, 3), [0, 5, 10, 15], 15, beta=0.0, scale=1.0, remaining=[0.0, 0.2, 0.5, 1.0])
    assert rule.fraction(3, 2) == pytest.approx(0.5)
    assert rule.fraction(2, 1) == pytest.approx(0.6)
    assert rule.fraction(1, 0) == pytest.approx(1.0)
    assert rule.fraction(3, 1) == pytest.approx(0.8)


def test_data_end_with_the_exact_data_end_retraces_a_self_similar_trajectory():
    """Frames x_k = x0 + c_k (T - x0): with x0 predicted exactly, every plan (all steps or a subsequence)
    passes through the stored frames and ends on x0."""
    torch.manual_seed(0)
    V, K = 7, 6
    template, x0 = torch.randn(V, 3), torch.randn(2, V, 3)
    frames = torch.stack([_self_similar_trajectory(x, template, K) for x in x0])  # (2, K, V, 3)
    remaining = remaining_distance(f.numpy() for f in frames)
    rule = DataEndStep(template, list(range(0, 10 * K, 10)), 10 * (K - 1), beta=0.0, scale=0.3,
                       remaining=remaining.tolist())
    gen = torch.Generator().manual_seed(0)
    phi = lambda x, t: (x0 - x) / 0.3  # noqa: E731  the exact data end
    for steps in (0, 2, 3):
        x = rule.start(2, gen, "cpu")
        assert torch.allclose(x, frames[:, -1])
        for step in rule.plan(steps):
            x = rule.reverse_step(x, step, phi, gen)
            assert torch.allclose(x, frames[:, step.next_index], atol=1e-5), (steps, step)
        assert torch.allclose(x, x0, atol=1e-5)


def test_remaining_distance_by_hand():
    f = np.zeros((3, 2, 3))
    f[1] = 1.0  # every coordinate 1 away from frame 0
    f[2, 0] = 2.0  # one of two points 2 away in each coordinate
    r = remaining_distance([f])
    assert r == pytest.approx([0.0, 1.0, math.sqrt(2.0)])


def test_gaussian_step_with_the_exact_noise_at_the_last_level_recovers_the_data():
    sched = GaussianSchedule(steps=10)
    rule = GaussianStep(6, sched)
    x0, eps = torch.randn(3, 6, 3), torch.randn(3, 6, 3)
    x1 = sched.noised(x0, torch.zeros(3, dtype=torch.long), eps)
    out = rule.reverse_step(x1, rule.plan()[-1], lambda x, t: eps, torch.Generator().manual_seed(0))
    assert torch.allclose(out, x0, atol=1e-5)
    assert [s.t for s in rule.plan()][:2] == [1.0, 0.9]
    assert rule.visited_times() == list(range(10, -1, -1))


def test_pinned_paper_loop():
    """A constant network output over the whole plan: the end state by hand (no noise)."""
    template = torch.zeros(3, 3)
    rule = PaperStep(template, [0, 1, 2, 3], 3, beta=0.0, scale=0.5)
    x = rule.start(1, torch.Generator(), "cpu")
    times = []
    for step in rule.plan():
        x = rule.reverse_step(x, step, lambda x_in, t: (times.append(float(t[0])), torch.ones_like(x_in))[1], None)
    assert times == pytest.approx([1.0, 2 / 3, 1 / 3])
    assert torch.allclose(x, torch.full((1, 3, 3), 1.5))


def test_rules_round_trip_through_a_checkpoint():
    template = torch.randn(4, 3)
    base = {"template_vertices": template, "template_faces": torch.zeros(0, 3), "frame_times": [0, 5, 10],
            "steps": 10, "kernel": "ddk", "train": {"beta": 0.1}, "n_target_points": 4, "gdk_steps": 7}
    for rule in (PaperStep(template, [0, 5, 10], 10, 0.1, 0.3),
                 DataEndStep(template, [0, 5, 10], 10, 0.1, 0.3, remaining=[0.0, 0.4, 0.9]),
                 GaussianStep(4, GaussianSchedule(steps=7))):
        back = rule_from_checkpoint({**base, "step_rule": rule.to_dict()})
        assert type(back) is type(rule) and back.to_dict() == rule.to_dict()


def test_checkpoint_before_step_rules_reads_as_the_paper_rule():
    ckpt = {"template_vertices": torch.zeros(2, 3), "frame_times": [0, 1], "steps": 1, "kernel": "ddk",
            "train": {"beta": 0.05}, "model": {"offset_scale": torch.tensor(0.125)}}
    rule = rule_from_checkpoint(ckpt)
    assert isinstance(rule, PaperStep) and rule.scale == 0.125 and rule.beta == 0.05


def test_data_end_rule_refuses_a_degenerate_distance_profile():
    with pytest.raises(ValueError, match="remaining"):
        DataEndStep(torch.zeros(2, 3), [0, 1, 2], 2, 0.0, 1.0, remaining=[0.0, 0.0, 1.0])


def test_build_rule_measures_the_store(tmp_path):
    """On a mock store: the data-end scale is the RMS distance of the frames to frame 0, over pairs."""
    import zarr

    from data_specs import mock_trajectory_store
    from trainer.data import TrajectoryPairs

    path = tmp_path / "s.zarr"
    mock_trajectory_store(path, n_shapes=4, steps=8, interval=2, n_points=16)
    data = TrajectoryPairs([path], split=None, shuffle=False)
    g = zarr.open_group(str(path), mode="r")
    meta = {"template_vertices": torch.from_numpy(np.asarray(g["template_vertices"][:])),
            "frame_times": list(g.attrs["frame_times"]), "steps": int(g.attrs["steps"]), "n_target_points": 16}
    rule = build_rule("ddk", "data_end", data, meta, beta=0.0, gdk_steps=10, measure_shapes=4)
    frames = np.asarray(g["frames"][:], dtype=np.float64)
    by_hand = np.sqrt(((frames[:, 1:] - frames[:, :1]) ** 2).mean())
    assert rule.scale == pytest.approx(by_hand, rel=1e-5)
    assert rule.remaining == pytest.approx(np.sqrt(((frames - frames[:, :1]) ** 2).mean(axis=(0, 2, 3))), rel=1e-6)
    assert isinstance(build_rule("ddk", "step", data, meta, 0.0, 10), PaperStep)
    with pytest.raises(ValueError, match="target"):
        build_rule("ddk", "x0", data, meta, 0.0, 10)


def test_set_chamfer_by_hand_and_against_the_metric():
    from trainer.metrics import chamfer_distance
    from trainer.schedules import set_chamfer

    a = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0], [0, 2, 0], [1, 0, 1]]])
    # a->b: 0 and 1 (to (1,0,1)), mean 0.5; b->a: 0, 4, 1, mean 5/3
    assert set_chamfer(a, b).item() == pytest.approx(0.5 + 5 / 3, rel=1e-5)
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(40, 3)), rng.normal(size=(30, 3))
    got = set_chamfer(torch.tensor(x[None]), torch.tensor(y[None])).item()
    assert got == pytest.approx(chamfer_distance(x, y), rel=1e-6)


def test_chamfer_weight_adds_the_set_term_and_ignores_point_order():
    torch.manual_seed(0)
    template, target = torch.randn(6, 3), torch.randn(2, 6, 3)
    common = dict(frame_times=[0, 10], steps=10, beta=0.0, scale=0.5, remaining=[0.0, 1.0])
    plain = DataEndStep(template, **common)
    with_set = DataEndStep(template, chamfer_weight=2.0, **common)
    batch = {"x_t": template.expand(2, -1, -1), "x_end": target, "t": torch.ones(2)}
    gen = torch.Generator().manual_seed(0)
    inp = with_set.training_input(batch, gen)
    phi = torch.randn(2, 6, 3)
    from trainer.schedules import set_chamfer

    pred = inp.x_in + 0.5 * phi
    assert torch.allclose(with_set.loss(phi, inp),
                          plain.loss(phi, inp) + 2.0 * set_chamfer(pred, target) / 0.25, rtol=1e-5)
    # a prediction that is the target with its points permuted pays only the per-point part
    perm = target[:, torch.randperm(6)]
    exact_set = (perm - inp.x_in) / 0.5
    assert torch.allclose(with_set.loss(exact_set, inp), plain.loss(exact_set, inp), atol=1e-5)
    assert (plain.loss(exact_set, inp) > 0).all()
    # the weight travels with the checkpoint
    ckpt = {"template_vertices": template, "step_rule": with_set.to_dict()}
    assert rule_from_checkpoint(ckpt).chamfer_weight == 2.0


def test_sampler_inputs_are_the_states_the_reverse_steps_visit():
    """inputs = "sampler": phi is trained at frame k on exactly the state that the reverse steps
    reach there from the template when every prediction is the data end (any trajectory shape)."""
    from trainer.sample import reverse

    torch.manual_seed(0)
    V, K = 9, 5
    template, x0 = torch.randn(V, 3), torch.randn(3, V, 3)
    remaining = [0.0, 0.3, 0.45, 0.8, 1.3]  # not self-similar: the DDK frames are off the line
    rule = DataEndStep(template, [0, 10, 20, 30, 40], 40, beta=0.0, scale=0.5, remaining=remaining, inputs="sampler")
    phi = lambda x, t: (x0 - x) / 0.5  # noqa: E731  the exact data end

    class Net:
        def phi(self, z):
            return phi

    gen = torch.Generator().manual_seed(0)
    path = reverse(Net(), rule, rule.start(3, gen, "cpu"), None, gen)  # frames K-1 .. 0
    for k in range(1, K):
        batch = {"x_t": torch.zeros(3, V, 3), "x_end": x0, "t": torch.full((3,), k / 4), "k": torch.full((3,), k)}
        inp = rule.training_input(batch, gen)
        assert torch.allclose(inp.x_in, path[K - 1 - k], atol=1e-5), k
    assert torch.allclose(path[-1], x0, atol=1e-5)
    # the stored frames are what "frames" feeds, and the choice round-trips through a checkpoint
    frames_rule = DataEndStep(template, [0, 10, 20, 30, 40], 40, beta=0.0, scale=0.5, remaining=remaining)
    x_t = torch.randn(3, V, 3)
    assert torch.equal(frames_rule.training_input({**batch, "x_t": x_t}, gen).x_in, x_t)
    back = rule_from_checkpoint({"template_vertices": template, "step_rule": rule.to_dict()})
    assert back.inputs == "sampler"
    with pytest.raises(ValueError, match="inputs must be one of"):
        DataEndStep(template, [0, 10], 10, beta=0.0, scale=1.0, remaining=[0.0, 1.0], inputs="line")


def test_what_a_rule_samples_is_a_rule_attribute_not_a_kind_string():
    """fit, sample and score ask the rule whether its samples deform the template (faces kept,
    pairs scoreable, a beta to set) instead of branching on kernel names."""
    import inspect

    import trainer.cli as cli
    import trainer.sample as sample_module
    from trainer.schedules import DataEndStep, GaussianStep, PaperStep

    assert PaperStep.deforms_template and DataEndStep.deforms_template and not GaussianStep.deforms_template
    for module in (sample_module, cli):
        source = inspect.getsource(module)
        assert 'kind.startswith("ddk")' not in source and 'kind == "gdk"' not in source
