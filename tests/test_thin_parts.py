"""The procedural quadrupeds of bench/thin_parts.py: distances by hand, and closed genus-0 meshes."""

from __future__ import annotations

import numpy as np
import pytest

from bench.thin_parts import KINDS, Capsule, Ellipsoid, quadruped_mesh, quadruped_parts


def _evaluate(expression: str, points: np.ndarray) -> np.ndarray:
    """The muparser expression pymeshlab evaluates, evaluated with numpy at points (N, 3)."""
    x, y, z = points.T
    return eval(expression.replace("^", "**"), {"min": np.minimum, "max": np.maximum, "sqrt": np.sqrt,
                                                "x": x, "y": y, "z": z})


def test_capsule_expression_is_the_distance_to_its_segment_less_the_radius():
    capsule = Capsule((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.5)
    points = np.array([[0.5, 2.0, 0.0],    # beside the middle: 2 - 0.5
                       [3.0, 0.0, 0.0],    # past the end b: 2 - 0.5
                       [-1.0, 0.0, 1.0],   # beyond the end a, off axis: sqrt(2) - 0.5
                       [0.25, 0.1, 0.0]])  # inside: 0.1 - 0.5
    np.testing.assert_allclose(_evaluate(capsule.expression(), points), [1.5, 1.5, np.sqrt(2) - 0.5, -0.4], atol=1e-9)


def test_ellipsoid_expression_is_zero_on_its_surface_and_the_distance_on_a_ball():
    ellipsoid = Ellipsoid((1.0, 0.0, 0.0), (0.5, 0.25, 0.25))
    surface = np.array([[1.5, 0.0, 0.0], [1.0, 0.25, 0.0], [1.0, 0.0, -0.25]])
    np.testing.assert_allclose(_evaluate(ellipsoid.expression(), surface), 0.0, atol=1e-12)
    ball = Ellipsoid((0.0, 0.0, 0.0), (0.3, 0.3, 0.3))
    np.testing.assert_allclose(_evaluate(ball.expression(), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])), [0.7, -0.3])


def _points_inside(part, rng) -> np.ndarray:
    """Points (N, 3) inside `part`: within 0.9 of a capsule's radius of its segment, or within half
    an ellipsoid's axes."""
    if isinstance(part, Capsule):
        offsets = rng.normal(size=(500, 3))
        offsets *= 0.9 * part.radius * rng.uniform(0, 1, (500, 1)) / np.linalg.norm(offsets, axis=1, keepdims=True)
        return part.a + rng.uniform(0, 1, (500, 1)) * np.subtract(part.b, part.a) + offsets
    return part.centre + rng.uniform(-0.5, 0.5, (500, 3)) * np.array(part.axes) / np.sqrt(3)


@pytest.mark.parametrize("kind", KINDS)
def test_the_parts_of_a_quadruped_are_one_connected_solid(kind):
    # a part apart from the rest would be a second component, which a sphere cannot become
    parts = quadruped_parts(kind)
    rng = np.random.default_rng(0)
    inside = [_points_inside(p, rng) for p in parts]
    for part, points in zip(parts, inside):
        assert (_evaluate(part.expression(), points) < 0).all()
    overlaps = lambda i, j: (_evaluate(parts[j].expression(), inside[i]) < 0).any() or (  # noqa: E731
        _evaluate(parts[i].expression(), inside[j]) < 0).any()
    reached, front = {0}, [0]
    while front:
        i = front.pop()
        for j in range(len(parts)):
            if j not in reached and overlaps(i, j):
                reached.add(j)
                front.append(j)
    assert reached == set(range(len(parts))), f"{kind}: parts {sorted(set(range(len(parts))) - reached)} are apart"


def test_the_cow_is_a_closed_genus_0_surface_with_thin_legs():
    v, f = quadruped_mesh("cow")
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2
    assert mesh.volume > 0
    assert abs(len(f) - 20000) <= 20
    # the legs reach down to y = -0.62 - 0.055 and are 0.11 thick: the lowest tenth of the shape is
    # four separate thin columns, no wider than a leg
    low = v[v[:, 1] < -0.5]
    assert low.size and abs(low[:, 1].min() + 0.675) < 0.01
    for x in (-0.38, 0.38):
        for z in (-0.13, 0.13):
            near = low[np.hypot(low[:, 0] - x, low[:, 2] - z) < 0.08]
            assert near.size and np.hypot(near[:, 0] - x, near[:, 2] - z).max() < 0.065


def test_an_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="cow"):
        quadruped_parts("horse")


def test_the_leg_gaps_lie_between_the_legs_of_a_pair_and_hold_no_part():
    from bench.thin_parts import leg_gaps

    boxes = leg_gaps("cow")
    assert len(boxes) == 2  # the front pair and the hind pair
    rng = np.random.default_rng(0)
    for lo, hi in boxes:
        # half the 0.15 gap between the inner walls (legs at z = +-0.13, radius 0.055) across z
        np.testing.assert_allclose([lo[2], hi[2]], [-0.0375, 0.0375])
        assert abs(hi[0] - lo[0] - 0.11) < 1e-12 and lo[1] < -0.5 and hi[1] < -0.15
        inside = lo + (hi - lo) * rng.random((2000, 3))
        distances = [np.asarray(_evaluate(part.expression(), inside)) for part in quadruped_parts("cow")]
        assert (np.min(distances, axis=0) > 0).all()  # outside every part


def test_leg_webs_counts_the_faces_in_a_gap_and_how_deep_they_reach():
    import trimesh

    from bench.thin_parts import leg_gaps, leg_webs

    lo, hi = leg_gaps("deer")[0]
    centre = (lo + hi) / 2
    height = hi[1] - lo[1]
    full = trimesh.creation.box(extents=[0.02, 0.98 * height, 0.02])
    full.apply_translation(centre)
    webs = leg_webs(full.vertices, full.faces, "deer", np.zeros(3), 1.0)
    assert webs["gap_faces"] == len(full.faces) and webs["web_depth"] > 0.95
    top = trimesh.creation.box(extents=[0.02, 0.2 * height, 0.02])
    top.apply_translation([centre[0], hi[1] - 0.15 * height, centre[2]])
    assert abs(leg_webs(top.vertices, top.faces, "deer", np.zeros(3), 1.0)["web_depth"] - 0.25) < 0.06
    # in a normalised frame: x = (raw - center) / scale
    center, scale = np.array([0.1, -0.2, 0.0]), 2.0
    moved = leg_webs((full.vertices - center) / scale, full.faces, "deer", center, scale)
    assert moved["gap_faces"] == len(full.faces)
    assert leg_webs(full.vertices + [0.0, 0.0, 0.3], full.faces, "deer", np.zeros(3), 1.0) == {"gap_faces": 0, "web_depth": 0.0}
