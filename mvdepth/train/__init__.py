"""Training: the depth loss, LR schedules, atomic checkpoints and the accelerate trainer."""

from mvdepth.train.loss import DepthLoss, gradient_loss, multi_scale_gradient_loss
from mvdepth.train.schedule import SCHEDULES, lr_multiplier

__all__ = ["SCHEDULES", "DepthLoss", "gradient_loss", "lr_multiplier", "multi_scale_gradient_loss"]
