"""Reward modules and the data they need: the five-peak landscape, the digits data set with its
classifier and T2I rewards, the scheduled reward mix, and the success-and-efficiency episode reward of
the grouped collector. Rewards read TensorDict entries and write one; they never import a simulator."""

from torchrl_tmpo.rewards.digit_classifier import (
    DigitClassifier,
    DigitClassifierTraining,
    load_or_train_digit_classifier,
    train_digit_classifier,
)
from torchrl_tmpo.rewards.digit_rewards import DigitCorrectnessReward, StrokeReward
from torchrl_tmpo.rewards.digits import DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, DigitsData, load_digits_images
from torchrl_tmpo.rewards.five_peaks import FivePeakReward
from torchrl_tmpo.rewards.reward_mix import ScheduledRewardMix
from torchrl_tmpo.rewards.success_efficiency import SuccessEfficiencyReward

__all__ = [
    "DIGIT_IMAGE_SHAPE",
    "DIGIT_NUM_CLASSES",
    "DigitClassifier",
    "DigitClassifierTraining",
    "DigitCorrectnessReward",
    "DigitsData",
    "FivePeakReward",
    "ScheduledRewardMix",
    "StrokeReward",
    "SuccessEfficiencyReward",
    "load_digits_images",
    "load_or_train_digit_classifier",
    "train_digit_classifier",
]
