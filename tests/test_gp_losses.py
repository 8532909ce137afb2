"""The paper's losses on known poses, and which parameters each training stage moves."""

from __future__ import annotations

import math

import numpy as np
import torch

from common.geometry import invert_transform, matrix_to_quat, quat_to_matrix
from services.gp.losses import (
    angular_loss,
    consistency_loss,
    global_batch,
    kernel_alignment_loss,
    pose_loss,
    quat_mul,
    quat_rotate,
    relative,
    stage1_loss,
    stage2_loss,
    stage_param_groups,
)
from services.gp.train import build_model
from tests.test_gp_synth import pose, tiny_config

torch.set_num_threads(1)


def _random_T(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = rng.uniform(-50, 50, 3)
    return T


def test_quaternion_algebra_matches_rotation_matrices() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        A, B = _random_T(rng), _random_T(rng)
        qa = torch.tensor(matrix_to_quat(A[:3, :3]))
        qb = torch.tensor(matrix_to_quat(B[:3, :3]))
        v = torch.tensor(rng.normal(size=3))
        assert np.allclose(quat_rotate(qa, v).numpy(), A[:3, :3] @ v.numpy(), atol=1e-9)
        R_ab = quat_to_matrix(quat_mul(qa, qb).numpy())
        assert np.allclose(R_ab, A[:3, :3] @ B[:3, :3], atol=1e-9)
        t, r = relative(torch.tensor(A[:3, 3]), qa, torch.tensor(B[:3, 3]), qb)
        T_rel = invert_transform(A) @ B
        assert np.allclose(t.numpy(), T_rel[:3, 3], atol=1e-9)
        assert np.allclose(quat_to_matrix(r.numpy()), T_rel[:3, :3], atol=1e-9)


def test_pose_loss_values() -> None:
    q = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    yaw = 0.3
    q_yaw = torch.tensor([[0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]])
    p = torch.zeros(1, 3)
    assert float(pose_loss(p + torch.tensor([[3.0, 4.0, 0.0]]), q, p, q, lam=10.0)) == 5.0
    # 1 - <q^, q>^2 = sin^2(theta / 2), and the sign of a quaternion does not matter
    assert math.isclose(float(angular_loss(q_yaw, q)[0]), math.sin(yaw / 2) ** 2, rel_tol=1e-6)
    assert math.isclose(float(angular_loss(-q_yaw, q_yaw)[0]), 0.0, abs_tol=1e-7)


def test_consistency_loss_sees_relative_error_only() -> None:
    """A common offset of both predictions (right relative pose) costs nothing; a wrong relative pose does."""
    A, B = pose(10.0, 5.0, 0.2), pose(12.0, 6.0, 0.35)
    shift = pose(7.0, -3.0, 0.5)  # the same rigid error applied to both predictions
    def pq(T: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor(T[None, :3, 3]), torch.tensor(matrix_to_quat(T[:3, :3])[None])
    (pa, qa), (pb, qb) = pq(A), pq(B)
    (sa, rsa), (sb, rsb) = pq(shift @ A), pq(shift @ B)
    same = consistency_loss((sa, sb), (rsa, rsb), (pa, pb), (qa, qb), lam=10.0)
    assert float(same) < 1e-9, f"rigidly shifted pair has consistency loss {float(same)}"
    (wb, rwb) = pq(pose(13.0, 6.0, 0.35))  # partner 1 m off
    wrong = consistency_loss((pa, wb), (qa, rwb), (pa, pb), (qa, qb), lam=10.0)
    assert abs(float(wrong) - 1.0) < 1e-6


def _batch(b: int = 4, crop: int = 32) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor],
                                               tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(0)
    imgs = tuple(torch.randint(0, 255, (b, 1, crop, crop), generator=g, dtype=torch.uint8) for _ in range(2))
    p = tuple(torch.rand(b, 3, generator=g) * 40 for _ in range(2))
    q = tuple(torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1) for _ in range(2))
    return imgs, p, q  # type: ignore[return-value]


def test_each_stage_trains_its_parameters_and_no_others() -> None:
    cfg = tiny_config(stage2_fc_lr_scale=0.1, stage2_context_lr_scale=0.01)  # the paper's stage 2
    net = build_model(cfg.model, torch.tensor([20.0, 20.0, 0.0]), torch.tensor([10.0, 10.0, 1.0]), seed=0)
    imgs, p, q = _batch()
    named = dict(net.named_parameters())
    for stage in (1, 2):
        groups = stage_param_groups(net, stage, cfg)
        if stage == 2:
            # inducing points near the batch's features, not on them: at zero distance an RBF kernel's gradient
            # is exactly zero, and where a CPU computes the features bit for bit alike the features' layers get none
            f = net.features(torch.cat(imgs))[0].detach().repeat(8, 1)
            net.init_gp(f + 0.1 * torch.randn(f.shape, generator=torch.Generator().manual_seed(0)))
        trained = {id(t) for g in groups for t in g["params"]}
        net.zero_grad(set_to_none=True)
        loss_fn = stage1_loss if stage == 1 else stage2_loss
        extra = () if stage == 1 else (100,)
        loss, _ = loss_fn(net, imgs, p, q, cfg, net, *extra)
        loss.backward()
        for name, t in named.items():
            if id(t) in trained:
                assert t.grad is not None and float(t.grad.abs().sum()) > 0, f"stage {stage}: {name} got no gradient"
            else:
                assert t.grad is None, f"stage {stage}: frozen {name} received a gradient"
        prefixes = {n.split(".")[0] for n, t in named.items() if id(t) in trained}
        if stage == 1:
            assert prefixes == {"backbone", "context", "mlp", "pos_branch", "quat_branch", "pos_head"}
        else:
            assert prefixes == {"gp", "likelihood", "mlp", "pos_branch", "quat_branch", "context"}
            lrs = {g["lr_scale"]: {n.split(".")[0] for n, t in named.items() if id(t) in {id(x) for x in g["params"]}}
                   for g in groups}
            assert lrs[cfg.stage2_fc_lr_scale] == {"mlp", "pos_branch", "quat_branch"}
            assert lrs[cfg.stage2_context_lr_scale] == {"context"}
            assert lrs[1.0] == {"gp", "likelihood"}


def test_kernel_alignment_matches_the_pairwise_reference() -> None:
    """The vectorised term equals a loop over pairs: near (< 3 sigma) and far means, summed."""
    g = torch.Generator().manual_seed(3)
    f = torch.randn(9, 4, generator=g)
    p = torch.cat([torch.rand(9, 2, generator=g) * 30, torch.zeros(9, 1)], dim=1)
    sigma = 5.0
    near, far = [], []
    for i in range(9):
        for j in range(i + 1, 9):
            kf = math.exp(-0.5 * float((f[i] - f[j]).square().sum()))
            dp = float((p[i] - p[j]).norm())
            kp = math.exp(-0.5 * dp**2 / sigma**2)
            (near if dp < 3 * sigma else far).append((kf - kp) ** 2)
    assert near and far
    ref = sum(near) / len(near) + sum(far) / len(far)
    assert math.isclose(float(kernel_alignment_loss(f, p, sigma)), ref, rel_tol=1e-5)
    # features that reproduce the position kernel cost nothing: f = p / sigma
    assert float(kernel_alignment_loss(p / sigma, p, sigma)) < 1e-12
    assert global_batch(f, p)[0] is f  # one process: the batch as given


def test_stage2_with_zero_scales_trains_the_gp_head_alone() -> None:
    """The `small` preset's stage 2 (FC and context scales 0): only the GP and its likelihood are trained."""
    cfg = tiny_config(stage2_fc_lr_scale=0.0, stage2_context_lr_scale=0.0)
    net = build_model(cfg.model, torch.tensor([20.0, 20.0, 0.0]), torch.tensor([10.0, 10.0, 1.0]), seed=0)
    groups = stage_param_groups(net, 2, cfg)
    trained = {id(t) for g in groups for t in g["params"]}
    prefixes = {n.split(".")[0] for n, t in net.named_parameters() if id(t) in trained}
    assert prefixes == {"gp", "likelihood"}
    assert all(not t.requires_grad for n, t in net.named_parameters() if n.split(".")[0] not in prefixes)
