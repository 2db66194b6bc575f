"""Ray hits against analytic planes, spheres and a rotated ellipsoid; bad rays get named errors."""

import numpy as np
import pytest

from services.sim.errors import RayInputError
from services.sim.raycast import (
    EllipsoidSet,
    HeightField,
    check_rays,
    intersect_ellipsoids,
    intersect_heightfield,
)


def _random_down_rays(rng, n):
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 0.2
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sphere_first_hits(o, d, centre, r):
    """(rays, spheres) distances to the first hit in closed form, inf where a ray misses:
    t = -b - sqrt(b^2 - c) with b = d.(o - c), c = |o - c|^2 - r^2."""
    oc = o[:, None, :] - centre[None]
    bb = np.einsum("nk,nmk->nm", d, oc)
    cc = np.einsum("nmk,nmk->nm", oc, oc) - r[None] ** 2
    disc = bb * bb - cc
    tt = -bb - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (tt > 0), tt, np.inf)


def _grid(fn, res=0.005, x0=-3.0, y0=-3.0, n=1201):
    x = x0 + np.arange(n) * res
    y = y0 + np.arange(n) * res
    X, Y = np.meshgrid(x, y)
    return HeightField(z=fn(X, Y).astype(np.float32), x0=x0, y0=y0, res=res)


def test_flat_plane_hits_are_exact():
    rng = np.random.default_rng(1)
    hf = _grid(lambda X, Y: np.full_like(X, 0.02))
    o = np.column_stack([rng.uniform(-0.5, 0.5, 2000), rng.uniform(-0.5, 0.5, 2000), rng.uniform(0.3, 1.5, 2000)])
    d = _random_down_rays(rng, 2000)
    t = intersect_heightfield(hf, o, d)
    expected = (o[:, 2] - 0.02) / -d[:, 2]
    inside = np.all(np.abs((o + expected[:, None] * d)[:, :2]) < 2.9, axis=1)
    assert inside.sum() > 1500
    np.testing.assert_allclose(t[inside], expected[inside], atol=1e-9)


def test_tilted_plane_hits_match_the_analytic_intersection():
    rng = np.random.default_rng(2)
    a, b, c = 0.08, -0.05, 0.01
    hf = _grid(lambda X, Y: a * X + b * Y + c)
    o = np.column_stack([rng.uniform(-0.5, 0.5, 2000), rng.uniform(-0.5, 0.5, 2000), rng.uniform(0.5, 1.5, 2000)])
    d = _random_down_rays(rng, 2000)
    # o_z + t d_z = a (o_x + t d_x) + b (o_y + t d_y) + c
    expected = (a * o[:, 0] + b * o[:, 1] + c - o[:, 2]) / (d[:, 2] - a * d[:, 0] - b * d[:, 1])
    hit = o + expected[:, None] * d
    inside = np.all(np.abs(hit[:, :2]) < 2.9, axis=1)
    t = intersect_heightfield(hf, o, d)
    # The lookup sits on a 1/32-cell lattice (0.16 mm here): allow a quarter millimetre.
    np.testing.assert_allclose(t[inside], expected[inside], atol=2.5e-4)


def test_rays_that_never_come_down_miss_the_ground():
    hf = _grid(lambda X, Y: np.zeros_like(X))
    d = np.array([[1.0, 0, 0.0], [0, 0.6, 0.8]])
    assert np.isnan(intersect_heightfield(hf, np.array([0, 0, 1.0]), d)).all()


def _spheres(rng, n):
    centre = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0, 0.5, n)])
    r = rng.uniform(0.02, 0.15, n)
    A = r[:, None, None] * np.eye(3)[None]
    owner = rng.integers(0, max(n // 4, 1), n)
    return centre, r, EllipsoidSet(centre=centre, A=A, owner=owner, n_owners=int(owner.max()) + 1)


def test_sphere_hits_match_the_closed_form_first_root():
    rng = np.random.default_rng(3)
    centre, r, es = _spheres(rng, 60)
    n = 4000
    o = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), np.full(n, 2.0)])
    # Aim half the rays at a sphere so many hit; the rest go anywhere.
    target = centre[rng.integers(0, len(centre), n)] + rng.normal(0, 0.08, (n, 3))
    d = np.where(rng.random((n, 1)) < 0.5, target - o, _random_down_rays(rng, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, idx = intersect_ellipsoids(es, o, d)
    tt = _sphere_first_hits(o, d, centre, r)
    best = tt.min(axis=1)
    hit = np.isfinite(best)
    assert 0.3 < hit.mean() < 0.95
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], best[hit], atol=1e-9)
    np.testing.assert_array_equal(idx[hit], tt.argmin(axis=1)[hit])


def test_rotated_ellipsoid_hit_lies_on_its_surface_and_matches_a_transformed_sphere():
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A = q @ np.diag([0.3, 0.1, 0.02])
    c = np.array([0.2, -0.1, 0.3])
    es = EllipsoidSet(centre=c[None], A=A[None], owner=np.array([0]), n_owners=1)
    o = np.array([0.0, 0.0, 2.0])
    g = rng.normal(size=(500, 3))
    inner = g / np.linalg.norm(g, axis=1, keepdims=True) * rng.uniform(0, 0.9, (500, 1))
    d = c + inner @ A.T - o  # every ray aims at a point inside the ellipsoid
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, idx = intersect_ellipsoids(es, o, d)
    assert np.isfinite(t).all() and (idx == 0).all()
    p = o + t[:, None] * d
    u = np.linalg.solve(A, (p - c).T).T
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-9)
    # The first root: just before the hit the ray is still outside.
    u_before = np.linalg.solve(A, (p - 1e-4 * d - c).T).T
    assert (np.linalg.norm(u_before, axis=1) > 1.0).all()
    # Aimed well outside it (|u| = 1.5 in every direction seen from o), rays pass by.
    miss = c + 1.5 * (g / np.linalg.norm(g, axis=1, keepdims=True)) @ A.T - o
    t2, _ = intersect_ellipsoids(es, o, miss / np.linalg.norm(miss, axis=1, keepdims=True))
    u_far = np.linalg.solve(A, (o - c))
    assert np.linalg.norm(u_far) > 1.5 and np.isnan(t2).mean() > 0.3


def test_moving_origins_are_culled_conservatively():
    """Origins spread along a line (a moving robot) still find every hit the brute force finds."""
    rng = np.random.default_rng(5)
    centre, r, es = _spheres(rng, 80)
    n = 3000
    o = np.column_stack([np.linspace(-0.3, 0.3, n), np.zeros(n), np.full(n, 1.8)])
    d = _random_down_rays(rng, n)
    t, _ = intersect_ellipsoids(es, o, d)
    tt = _sphere_first_hits(o, d, centre, r)
    best = tt.min(axis=1)
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(best))


@pytest.mark.parametrize("dirs, what", [
    (np.zeros((4, 2)), "shape"),
    (np.array([[np.nan, 0.0, 1.0]]), "NaN"),
    (np.array([[0.0, 0.0, 0.0]]), "zero-length"),
])
def test_bad_rays_raise_a_named_error(dirs, what):
    with pytest.raises(RayInputError, match=what):
        check_rays(np.zeros(3), dirs)


def test_outline_points_are_on_the_ellipsoid_and_the_view_rays_graze_it():
    """The renderer's silhouettes: every outline point lies on the surface, its normal is
    perpendicular to the line of sight (a tangent ray), for random ellipsoids and eyes."""
    from services.sim.raycast import ellipsoid_normals
    from services.sim.render import silhouettes

    rng = np.random.default_rng(6)
    m = 50
    q = np.linalg.qr(rng.normal(size=(m, 3, 3)))[0]
    A = q * rng.uniform(0.002, 0.3, (m, 1, 3))  # columns scaled: leaves as thin as 2 mm
    centre = rng.normal(0, 0.5, (m, 3))
    eye = np.array([0.3, -0.2, 2.5])
    es = EllipsoidSet(centre=centre, A=A, owner=np.arange(m), n_owners=m)
    X, ok = silhouettes(centre, A, es.A_inv, eye)
    assert ok.all()
    u = np.einsum("mij,mkj->mki", es.A_inv, X - centre[:, None])
    np.testing.assert_allclose(np.linalg.norm(u, axis=2), 1.0, atol=1e-9)
    n = ellipsoid_normals(es, np.repeat(np.arange(m), X.shape[1]), X.reshape(-1, 3))
    sight = X.reshape(-1, 3) - eye
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    assert np.abs((n * sight).sum(1)).max() < 1e-9


def test_coarse_soil_march_agrees_with_a_fine_reference_on_clods(small_sim):
    """The default march (3 cm steps, local bounds, bisection, secant) against 2 mm steps on a
    field of clods: sub-millimetre except the rare ray that grazes a bump between two samples."""
    from services.lidar.virtual import rosette_directions
    from services.sim.geometry import rotate

    hf = small_sim.scene.hf
    d = rotate(rosette_directions(np.arange(20000) * 1e-5), small_sim.kin.R_world_lidar)
    o = small_sim.kin.lidar_origin(0.5)
    ref = intersect_heightfield(hf, o, d, step_m=0.002, max_steps=400, refine=12)
    err = np.abs(intersect_heightfield(hf, o, d) - ref)
    assert np.isfinite(err).all()
    assert np.percentile(err, 99) < 5e-4 and (err > 0.005).mean() < 1e-3


def test_scan_order_and_shuffled_rays_find_the_same_hits_as_brute_force(small_sim):
    """Culling works on blocks of neighbouring rays; out-of-order input is sorted first, so the hits
    never depend on the order the rays come in."""
    from services.lidar.virtual import rosette_directions
    from services.sim.bench import _brute_ellipsoids

    es = small_sim.scene.ell
    o = small_sim.kin.lidar_origin(1.0)
    d = rosette_directions(np.arange(4000) * 1e-5) @ small_sim.kin.R_world_lidar.T
    t_scan, h_scan = intersect_ellipsoids(es, o, d)
    perm = np.random.default_rng(0).permutation(len(d))
    t_shuf, h_shuf = intersect_ellipsoids(es, o, d[perm])
    t_ref, h_ref = _brute_ellipsoids(es, o, d)
    assert (h_ref >= 0).mean() > 0.2  # the rays do meet plants
    np.testing.assert_array_equal(h_scan, h_ref)
    np.testing.assert_array_equal(h_shuf, h_ref[perm])
    np.testing.assert_allclose(t_scan, t_ref, atol=1e-9)
    np.testing.assert_allclose(t_shuf, t_ref[perm], atol=1e-9)


def test_origins_far_apart_are_cast_as_separate_bundles(small_sim):
    """A batch of rays across the robot's restart at the field's end has origins metres apart; the
    caster splits it (culling with spheres inflated by metres took seconds) and still finds what
    brute force finds from each origin."""
    from services.lidar.virtual import rosette_directions
    from services.sim.bench import _brute_ellipsoids

    es = small_sim.scene.ell
    d = rosette_directions(np.arange(2000) * 1e-5) @ small_sim.kin.R_world_lidar.T
    o = np.repeat([small_sim.kin.lidar_origin(1.0), small_sim.kin.lidar_origin(3.0)], [1500, 500], axis=0)
    t, h = intersect_ellipsoids(es, o, d)
    near, far = _brute_ellipsoids(es, o[0], d[:1500]), _brute_ellipsoids(es, o[-1], d[1500:])
    np.testing.assert_array_equal(h, np.concatenate([near[1], far[1]]))
    np.testing.assert_allclose(t, np.concatenate([near[0], far[0]]), atol=1e-9)
    assert (h >= 0).mean() > 0.2


def test_an_ellipsoid_whose_matrix_is_not_its_semi_axes_is_bounded_by_its_reach():
    """A symmetric A (long axis along (0, 1, 1)): its columns are 0.71 long but it reaches 1.0 from
    its centre; culling with the longest column missed rays at its ends."""
    from services.sim.bench import _brute_ellipsoids
    from services.sim.raycast import EllipsoidSet

    u, v = np.array([0, 1.0, 1.0]) / np.sqrt(2), np.array([0, 1.0, -1.0]) / np.sqrt(2)
    A = np.outer(u, u) + 0.05 * np.outer(v, v) + 0.05 * np.outer([1.0, 0, 0], [1.0, 0, 0])
    es = EllipsoidSet(centre=np.array([[5.0, 0, 0]]), A=A[None], owner=np.array([0]), n_owners=1)
    assert es.radius[0] == pytest.approx(1.0)
    along = np.linspace(-0.98, 0.98, 64)[:, None] * u + [5.0, 0, 0]  # rays at points along its long axis
    d = along / np.linalg.norm(along, axis=1, keepdims=True)
    t, h = intersect_ellipsoids(es, np.zeros(3), d)
    t_ref, h_ref = _brute_ellipsoids(es, np.zeros(3), d)
    assert (h_ref == 0).all()
    np.testing.assert_array_equal(h, h_ref)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
