"""Primitives: construction, padding, masks, validation, round trip."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives, quat_to_matrix


def test_quat_to_matrix_matches_scipy():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ours = quat_to_matrix(torch.as_tensor(q)).numpy()
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is (x, y, z, w)
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_from_scene_masks_zero_volume_and_pads():
    scene = [Cuboid([1, 0, 0], [0.1, 0.2, 0.3]), Cuboid([0, 0, 0], [0.0, 1.0, 1.0]),
             Cylinder([0, 1, 0], 0.1, 0.2, [math.cos(0.3), 0, 0, math.sin(0.3)])]
    prims = Primitives.from_scene(scene, num_cuboids=4, num_cylinders=2)
    assert prims.cuboid_mask.tolist() == [True, False, False, False]
    assert prims.cylinder_mask.tolist() == [True, False]
    assert prims.batch_shape == ()
    back = prims.to_obstacles()
    assert len(back) == 2
    np.testing.assert_allclose(back[1].quat, scene[2].quat, atol=1e-7)


def test_stack_pads_to_largest():
    a = Primitives.from_scene([Cuboid([1, 0, 0], [0.1] * 3), Cuboid([2, 0, 0], [0.1] * 3)])
    b = Primitives.from_scene([Cylinder([0, 0, 0], 0.1, 0.1)])
    s = Primitives.stack([a, b])
    assert s.batch_shape == (2,)
    assert s.cuboid_centers.shape == (2, 2, 3) and s.cylinder_radii.shape == (2, 1)
    assert s.cuboid_mask.tolist() == [[True, True], [False, False]]
    assert s.cuboid_quats[1, 0].tolist() == [1, 0, 0, 0]  # padding keeps a unit quaternion
    assert s[1].cylinder_mask.tolist() == [True]
    assert s.to(dtype=torch.float64).dtype == torch.float64 and s.to(dtype=torch.float64).cuboid_mask.dtype == torch.bool


@pytest.mark.parametrize("make, match", [
    (lambda: Cuboid([0, 0, 0], [-1, 1, 1]), "dims"),
    (lambda: Cuboid([0, 0, float("nan")], [1, 1, 1]), "finite"),
    (lambda: Cuboid([0, 0, 0], [1, 1, 1], [0, 0, 0, 0]), "quaternion"),
    (lambda: Cylinder([0, 0, 0], -0.1, 1.0), "radius"),
])
def test_bad_primitives_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_validate_names_the_field():
    good = Primitives.from_scene([Cuboid([1, 0, 0], [0.1] * 3)])
    with pytest.raises(ValueError, match="cuboid_dims"):
        Primitives(good.cuboid_centers, good.cuboid_dims[:, :2], good.cuboid_quats, good.cuboid_mask,
                   good.cylinder_centers, good.cylinder_radii, good.cylinder_heights, good.cylinder_quats,
                   good.cylinder_mask)
    with pytest.raises(ValueError, match="cuboid_centers contains NaN"):
        Primitives(good.cuboid_centers * float("nan"), good.cuboid_dims, good.cuboid_quats, good.cuboid_mask,
                   good.cylinder_centers, good.cylinder_radii, good.cylinder_heights, good.cylinder_quats,
                   good.cylinder_mask)
    with pytest.raises(TypeError, match="Cuboid or Cylinder"):
        Primitives.from_scene([Cuboid([1, 0, 0], [0.1] * 3), "box"])
