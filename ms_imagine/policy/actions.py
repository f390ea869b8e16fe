"""From generated clouds to gripper actions (paper, Method: "Estimating the Action").

The model sees centred clouds P_a - c_a and P_b - c_b.  Kabsch fits (index correspondence) give T_a_hat, T_b_hat
from those centred clouds to the generated ones.  With C_x the translation by c_x, the world-frame transforms that
carry the observed clouds onto the imagined configuration are T_x_hat C_x^-1, so:

- pick:  the gripper's canonical frame in the world is  (T_b_hat C_b^-1)^-1 = C_b T_b_hat^-1  (the paper's
  a_pick = T_b^-1, plus the centring offset), and the TCP pose is that times the TCP's pose in the canonical gripper
  frame (identity when the canonical gripper cloud is given in the TCP frame);
- place / preplace: the world motion of object b is  C_a (T_a_hat^-1 T_b_hat) C_b^-1  (the paper's
  a_place = T_a^-1 T_b with the true inverse), and since the object moves rigidly with the gripper, the new TCP pose
  is that motion times the current TCP pose.

All functions are batched over leading dims and take / return torch tensors.
"""

from __future__ import annotations

import torch

from ms_imagine.geometry import invert_transform, pick_action, place_action, rigid_fit

__all__ = ["translation", "fit_parts", "pick_pose_world", "place_motion_world", "place_tcp_world"]


def translation(c: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 4, 4) pure translation."""
    T = torch.eye(4, dtype=c.dtype, device=c.device).expand(*c.shape[:-1], 4, 4).clone()
    T[..., :3, 3] = c
    return T


def fit_parts(pa: torch.Tensor, pb: torch.Tensor, generated: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Kabsch fits: pa (..., n_a, 3), pb (..., n_b, 3) (the clouds the model saw), generated (..., n_a + n_b, 3)
    -> (T_a_hat, T_b_hat), each (..., 4, 4), with T_a_hat pa ~ generated[:n_a] and T_b_hat pb ~ generated[n_a:].
    Fitted in float64."""
    n_a = pa.shape[-2]
    g = generated.double()
    T_a = rigid_fit(pa[..., :3].double(), g[..., :n_a, :]).T
    T_b = rigid_fit(pb[..., :3].double(), g[..., n_a:, :]).T
    return T_a, T_b


def pick_pose_world(T_b_hat: torch.Tensor, c_b: torch.Tensor, tcp_in_gripper: torch.Tensor | None = None
                    ) -> torch.Tensor:
    """World TCP pose for the grasp: C_b T_b_hat^-1 [tcp_in_gripper].  (..., 4, 4), (..., 3) -> (..., 4, 4)."""
    T = translation(c_b.to(T_b_hat.dtype)) @ pick_action(T_b_hat)
    if tcp_in_gripper is not None:
        T = T @ tcp_in_gripper.to(T.dtype)
    return T


def place_motion_world(T_a_hat: torch.Tensor, T_b_hat: torch.Tensor, c_a: torch.Tensor, c_b: torch.Tensor
                       ) -> torch.Tensor:
    """World rigid motion of object b: C_a (T_a_hat^-1 T_b_hat) C_b^-1."""
    dt = T_a_hat.dtype
    return translation(c_a.to(dt)) @ place_action(T_a_hat, T_b_hat) @ invert_transform(translation(c_b.to(dt)))


def place_tcp_world(motion: torch.Tensor, current_tcp: torch.Tensor) -> torch.Tensor:
    """The TCP pose after the object (held rigidly) undergoes `motion`: motion @ current_tcp."""
    return motion @ current_tcp.to(motion.dtype)
