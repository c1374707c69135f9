"""Props: the class-id function, and every prop compiles, steps and deforms as it should."""

import numpy as np
import pytest

from cmtouch.data.objects import NUM_PROPS_CLASSES
from cmtouch.sim import props
from cmtouch.sim.env import HandPhysics
from cmtouch.sim.probing import press_fingertip
from cmtouch.sim.scene import build_scene


def test_class_id_round_trip_covers_0_to_47():
    ids = [props.class_id(p.shape, p.size_index, p.soft) for p in props.all_props()]
    assert ids == list(range(48))
    assert props.NUM_PROPS == NUM_PROPS_CLASSES  # the construction makes the data layer's class count
    assert props.prop(0).name == "rigid_cube_30mm"
    assert props.prop(1).soft and props.prop(1).shape == "cube"
    assert props.prop(47) == props.Prop(47, "ellipsoid", 5, True)


@pytest.mark.parametrize("bad", [-1, 48, 3.5, "7"])
def test_invalid_class_id_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="out of range"):
        props.prop(bad)


def test_invalid_shape_and_size():
    with pytest.raises(ValueError, match="unknown prop shape"):
        props.class_id("torus", 0, False)
    with pytest.raises(ValueError, match="size index"):
        props.class_id("cube", 6, False)


def _step_under_random_commands(key, seconds=1.0, seed=0):
    scene = build_scene(key)
    phys = HandPhysics(scene)
    phys.reset_with_object(np.array([0.0, 0.0, -scene.height]), np.array([1.0, 0.0, 0.0, 0.0]))
    rng = np.random.default_rng(seed)
    for _ in range(int(seconds * 30)):
        assert phys.step_velocity(rng.uniform(-2.0, 2.0, size=20)), f"{key}: unstable"
    assert np.isfinite(phys.data.qpos).all() and np.isfinite(phys.data.qvel).all()
    assert sum(w.number for w in phys.data.warning) == 0


@pytest.mark.slow
@pytest.mark.parametrize("class_id", range(48))
def test_every_prop_compiles_and_steps_without_warning(class_id):
    _step_under_random_commands(f"prop:{class_id}")


def test_one_rigid_and_one_soft_prop_step_without_warning():
    for key in ("prop:14", "prop:15"):
        _step_under_random_commands(key)


@pytest.mark.slow
@pytest.mark.parametrize("shape", props.SHAPES)
@pytest.mark.parametrize("size_index", range(6))
def test_soft_props_indent_where_rigid_twins_do_not(shape, size_index):
    soft = press_fingertip(f"prop:{props.class_id(shape, size_index, True)}")
    rigid = press_fingertip(f"prop:{props.class_id(shape, size_index, False)}")
    assert soft.contacts[1] and rigid.contacts[1]
    assert soft.indentation >= 0.002, f"soft {shape} {size_index}: {soft.indentation * 1e3:.2f} mm"
    assert rigid.indentation < 0.0005, f"rigid {shape} {size_index}: {rigid.indentation * 1e3:.2f} mm"


def test_soft_cube_indents_rigid_cube_does_not():
    assert press_fingertip("prop:1").indentation >= 0.002
    assert press_fingertip("prop:0").indentation < 0.0005
