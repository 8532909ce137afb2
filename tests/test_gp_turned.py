"""The turned choice (services.gp.turned): System 1 predicts on the BEV and on the BEV turned 180° about the robot
and keeps the answer the GP is more certain of, the turned one's heading turned back. Against hand-made
predictions, and through SeedPredictor and predict_frames with the tiny model trained on the synthetic route."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import ModelError
from common.geometry import quat_to_matrix, rotation_angle
from services.gp.dataset import FrameSet
from services.gp.model import PoseNet, Prediction
from services.gp.serve import SeedPredictor
from services.gp.train import predict_frames
from services.gp.turned import HALF_TURN_Z, choose_turned, split_batch, turn_images
from tests.test_gp_serve import trained  # noqa: F401 (the module-scoped tiny model fixture)
from tests.test_gp_synth import BEV

torch.set_num_threads(1)


def yaw_quat(yaw: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


def test_the_more_certain_view_is_kept_and_a_turned_heading_is_turned_back() -> None:
    plain = Prediction(torch.tensor([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]]), torch.ones(2, 3),
                       torch.tensor([yaw_quat(0.1), yaw_quat(0.2)]), torch.tensor([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]]))
    turned = Prediction(torch.tensor([[9.0, 9.0, 0.0], [30.0, 40.0, 0.0]]), 2 * torch.ones(2, 3),
                        torch.tensor([yaw_quat(0.3), yaw_quat(0.4)]), torch.tensor([[2.0, 2.0, 2.0], [1.0, 1.0, 1.0]]))
    got, pick = choose_turned(plain, turned)
    assert pick.tolist() == [False, True] and got.turned is not None and got.turned.tolist() == [False, True]
    assert got.position.tolist() == [[1.0, 2.0, 0.0], [30.0, 40.0, 0.0]]
    assert got.variance is not None and got.variance[:, 0].tolist() == [1.0, 2.0]
    q = got.quaternion.double().numpy()
    assert np.allclose(q[0], yaw_quat(0.1))
    # the turned view is of a robot facing the other way: the robot's heading is the prediction's + pi
    R = quat_to_matrix(q[1])
    assert np.degrees(np.arctan2(R[1, 0], R[0, 0])) == pytest.approx(np.degrees(0.4 + np.pi) - 360.0, abs=1e-4)
    assert np.allclose(HALF_TURN_Z, [0, 0, 1, 0])
    with pytest.raises(ModelError, match="stage-2"):
        choose_turned(Prediction(plain.position, None, plain.quaternion), turned)


def test_turning_twice_is_the_identity_and_the_robot_stays_at_the_centre() -> None:
    img = np.zeros((1, 6, 6), np.uint8)
    img[0, 0, 1] = 7  # one cell ahead-left of the centre
    t = turn_images(img)
    assert t[0, 5, 4] == 7 and t.sum() == 7  # the point reflected through the centre
    assert np.array_equal(turn_images(t), img)


def seed(sp: SeedPredictor, image: np.ndarray) -> Any:
    return sp.predict(image, resolution_m=BEV.resolution_m, size_m=BEV.size_m, z_min_m=BEV.z_min_m,
                      z_max_m=BEV.z_max_m, source_stamp_ns=1)


def test_a_bev_of_a_street_driven_the_other_way_is_served_from_its_turned_view(
        trained: tuple[PoseNet, dict[str, Any], FrameSet, Any]) -> None:  # noqa: F811
    net, meta, frames, path = trained
    plain = SeedPredictor(net, meta, str(path))
    choice = SeedPredictor(net, meta, str(path), turned_choice=True)
    # route frames where the GP is more certain of the frame as driven than of its turned view
    crops = frames.images[:, 4:36, 4:36]  # the 32 px centre crop of the 40 px BEVs
    both = net.predict(torch.from_numpy(np.concatenate([crops, turn_images(crops)]))[:, None])
    p, t = split_batch(both, len(frames.images))
    assert p.latent_variance is not None and t.latent_variance is not None
    sure = np.flatnonzero((p.latent_variance.sum(-1) < t.latent_variance.sum(-1)).numpy())
    assert len(sure) > 0.8 * len(frames.images)  # the training route as driven is what the GP knows
    for i in sure[::9]:
        img = frames.images[i]
        as_driven = seed(plain, img)
        # (batches of 2 against 1: float32 kernels differ in the last digits)
        assert np.allclose(seed(choice, img).position, as_driven.position, atol=1e-3)  # kept as it is
        other_way = seed(choice, turn_images(img))  # the same place seen facing the other way
        assert np.allclose(other_way.position, as_driven.position, atol=1e-3)
        # its heading: the one the GP reads off the driven view, turned by half a turn
        angle = rotation_angle(quat_to_matrix(other_way.quaternion), quat_to_matrix(as_driven.quaternion))
        assert np.degrees(angle) == pytest.approx(180.0, abs=0.1)  # (acos is flat at 180°)
        assert not np.allclose(seed(plain, turn_images(img)).position, as_driven.position, atol=1e-2)


def test_predict_frames_with_the_turned_choice_equals_the_served_seeds(
        trained: tuple[PoseNet, dict[str, Any], FrameSet, Any]) -> None:  # noqa: F811
    net, meta, frames, path = trained
    choice = SeedPredictor(net, meta, str(path), turned_choice=True)
    idx = np.arange(0, len(frames), 5, dtype=np.int64)
    images = frames.images.copy()
    images[idx[::2]] = turn_images(images[idx[::2]])  # half of them seen facing the other way
    turned_frames = dataclasses.replace(frames, images=images)
    got = predict_frames(net, turned_frames, idx, 32, batch=4, turned_choice=True)
    assert got.turned is not None and got.turned.dtype == torch.bool
    for n, i in enumerate(idx):
        s = seed(choice, images[i])
        assert np.allclose(got.position[n].numpy(), s.position, atol=1e-3)  # across batch sizes: float32 kernels
        assert np.allclose(np.abs(got.quaternion[n].double().numpy() @ s.quaternion), 1.0, atol=1e-5)
    assert got.turned[::2].float().mean() > 0.5 > got.turned[1::2].float().mean()
