"""Fingertip touch: forces in the pressing fingertip only, taxels by position."""

import numpy as np

from cmtouch.sim.env import HandPhysics
from cmtouch.sim.hand import FINGERS
from cmtouch.sim.probing import press_fingertip
from cmtouch.sim.scene import build_scene
from cmtouch.sim.touch import reduce_grid


def test_press_reads_normal_and_tangential_force_in_that_fingertip_only():
    for finger in ("ff", "mf", "rf"):
        r = press_fingertip("prop:12", finger=finger, offset=(0.004, 0.002))
        i = FINGERS.index(finger)
        assert r.contacts[i] and r.contacts.sum() == 1
        assert r.grid[i, ..., 0].sum() > 0.1  # pressing → positive normal force (N)
        assert np.abs(r.grid[i, ..., 1:]).sum() > 1e-4  # and a tangential component
        others = np.delete(r.grid, i, axis=0)
        assert np.all(others == 0.0)


def test_no_force_without_contact():
    scene = build_scene("prop:0")
    phys = HandPhysics(scene)
    phys.reset_with_object(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0, 0.0]))  # object far away
    rng = np.random.default_rng(0)
    for _ in range(30):
        phys.step_velocity(rng.uniform(-1, 1, size=20))
        grid, contacts = phys.touch_grid()
        # Fingers may touch each other (the hand's own contact pairs); the object never.
        assert not contacts.any()
    phys.reset_with_object(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    grid, contacts = phys.touch_grid()
    assert np.all(grid == 0) and not contacts.any()


def test_different_spots_of_one_pad_light_different_taxels():
    lit = []
    for along in (-0.008, 0.0, 0.008):
        for across in (-0.004, 0.004):
            r = press_fingertip("prop:12", finger="mf", offset=(along, across), knuckle_angle=0.2)
            taxels = np.abs(r.grid[1]).sum(-1)
            assert taxels.sum() > 0
            lit.append(np.unravel_index(np.argmax(taxels), taxels.shape))
    assert len(set(lit)) >= 4, lit


def test_reduce_grid_is_abs_sum_per_fingertip():
    rng = np.random.default_rng(0)
    grid = rng.normal(size=(7, 5, 4, 4, 3)).astype(np.float32)
    out = reduce_grid(grid)
    assert out.shape == (7, 15) and out.dtype == np.float32
    ref = np.stack([[np.abs(g[f]).sum(axis=(0, 1)) for f in range(5)] for g in grid]).reshape(7, 15)
    np.testing.assert_allclose(out, ref, rtol=1e-6)
