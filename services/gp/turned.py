"""The turned choice for System 1's own prediction: the BEV and the BEV turned 180° about the robot, and the
prediction the GP is more certain of.

The network never saw a street from the direction no training session drove it (the campus's later test sessions
drive many the other way); the BEV turned half a turn is what that street looks like from the direction it was
driven in, so the network's prediction for it is the robot's position, with the heading turned back by half a
turn. Which of the two to believe is what the GP's latent variance says (its uncertainty about its mean: it grows
away from the training features; the learned noise, in every predictive variance alike, does not). On the campus
(bench/RESULTS.md) the latent variance picks the better of the two nearly as often as an oracle does.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from common.errors import ModelError
from common.geometry import quat_multiply
from services.gp.model import Prediction

#: x, y, z, w of a half turn about the body's z axis: the robot's rotation is the turned view's R · Rz(pi)
HALF_TURN_Z = np.array([0.0, 0.0, 1.0, 0.0])


def turn_images(images: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(..., S, S) BEVs turned 180° about their centre (the robot): the view of a robot facing the other way."""
    return np.ascontiguousarray(np.rot90(images, 2, axes=(-2, -1)))


def choose_turned(plain: Prediction, turned: Prediction) -> tuple[Prediction, Tensor]:
    """Per frame, the prediction of the plain or of the turned view, whichever has the smaller latent variance
    (summed over x, y, z); a turned one's quaternion turned back by HALF_TURN_Z. Returns (prediction, (N,) bool:
    the turned view was chosen). Both need the GP's variances (stage 2): ModelError otherwise."""
    if plain.latent_variance is None or turned.latent_variance is None or plain.variance is None \
            or turned.variance is None:
        raise ModelError("the turned choice needs the GP's variances: expected a stage-2 model, found none")
    pick = turned.latent_variance.sum(-1) < plain.latent_variance.sum(-1)
    col = pick[:, None]
    q = turned.quaternion
    back = torch.from_numpy(quat_multiply(q.detach().cpu().double().numpy(), HALF_TURN_Z)).to(q.dtype).to(q.device)
    features = None
    if plain.features is not None and turned.features is not None:
        features = torch.where(col, turned.features, plain.features)
    return Prediction(torch.where(col, turned.position, plain.position),
                      torch.where(col, turned.variance, plain.variance),
                      torch.where(col, back, plain.quaternion),
                      torch.where(col, turned.latent_variance, plain.latent_variance), features, pick), pick


def split_batch(pred: Prediction, n: int) -> tuple[Prediction, Prediction]:
    """A Prediction of a batch [n plain views, n turned views] -> (plain, turned)."""
    def part(t: Tensor | None, a: int, b: int) -> Tensor | None:
        return None if t is None else t[a:b]

    halves = []
    for a, b in ((0, n), (n, 2 * n)):
        halves.append(Prediction(pred.position[a:b], part(pred.variance, a, b), pred.quaternion[a:b],
                                 part(pred.latent_variance, a, b), part(pred.features, a, b)))
    return halves[0], halves[1]
