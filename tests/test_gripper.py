import numpy as np

from ms_imagine import gripper


def test_shipped_gripper_cloud_is_reproducible():
    shipped = gripper.gripper_cloud()
    assert shipped.shape == (gripper.NUM_POINTS, 6) and shipped.dtype == np.float32
    np.testing.assert_allclose(gripper.sample_gripper_cloud(), shipped, atol=1e-7)


def test_gripper_cloud_geometry():
    c = gripper.gripper_cloud()
    xyz, rgb = c[:, :3], c[:, 3:]
    fingers = (rgb[:, 0] < 0.5)
    assert 0.05 < fingers.mean() < 0.5
    # open fingers: symmetric about the closing axis, tips just past the TCP along +z, 8 cm apart at most
    f = xyz[fingers]
    assert abs(f[:, 1].mean()) < 5e-3 and f[:, 1].max() > 0.04 and f[:, 1].min() < -0.04
    assert 0 < xyz[:, 2].max() < 0.02
    assert (rgb >= 0).all() and (rgb <= 1).all()
