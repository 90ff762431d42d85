"""Digits data, the digit classifier and its cache, and the rewards built on them."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

sklearn_datasets = pytest.importorskip("sklearn.datasets")

from torchrl_tmpo.rewards import (  # noqa: E402
    DigitClassifier,
    DigitClassifierTraining,
    DigitCorrectnessReward,
    ScheduledRewardMix,
    StrokeReward,
    load_digits_images,
    load_or_train_digit_classifier,
    train_digit_classifier,
)
from torchrl_tmpo.rewards import digit_classifier as digit_classifier_module  # noqa: E402

QUICK = DigitClassifierTraining(epochs=3)

# One worker runs every test of this module: its module-scoped fixtures are built once (make test: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("digit_rewards")


@pytest.fixture(scope="module")
def digits():
    return load_digits_images()


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("digit_cache")


@pytest.fixture(scope="module")
def classifier(cache_dir) -> DigitClassifier:
    return load_or_train_digit_classifier(cache_dir, QUICK)


# ----------------------------------------------------------------- data

def test_digits_are_sklearns_pixels_scaled_to_plus_minus_one(digits):
    raw = sklearn_datasets.load_digits()
    assert digits.images.shape == (1797, 1, 8, 8) and digits.images.dtype == torch.float32
    expected = torch.as_tensor(raw.images, dtype=torch.float32)[:, None] / 8.0 - 1.0
    torch.testing.assert_close(digits.images, expected)
    assert digits.images.min() == -1.0 and digits.images.max() == 1.0
    assert digits.labels.dtype == torch.long
    assert torch.bincount(digits.labels).tolist() == np.bincount(raw.target).tolist()


def test_digits_dtype_is_honoured_and_checked():
    assert load_digits_images(torch.float64).images.dtype == torch.float64
    with pytest.raises(TypeError, match="floating-point.*int64"):
        load_digits_images(torch.long)


# ----------------------------------------------------------------- classifier and its cache

def test_classifier_refuses_images_of_another_shape():
    with pytest.raises(ValueError, match=r"\[\*B, 1, 8, 8\].*\(2, 1, 7, 8\)"):
        DigitClassifier()(torch.zeros(2, 1, 7, 8))


def test_classifier_clips_pixels_to_the_data_range():
    classifier = DigitClassifier()
    image = torch.randn(3, 1, 8, 8) * 3
    torch.testing.assert_close(classifier(image), classifier(image.clamp(-1, 1)))


def test_quick_classifier_recognises_most_digits(classifier, digits):
    assert classifier.heldout_accuracy > 0.9
    with torch.no_grad():
        accuracy = (classifier(digits.images).argmax(-1) == digits.labels).float().mean().item()
    assert accuracy > 0.9


def test_cache_is_read_back_without_training(classifier, cache_dir, monkeypatch):
    files = sorted(cache_dir.iterdir())
    assert len(files) == 1 and files[0].suffix == ".pt"  # no temporary file left behind
    stored = torch.load(files[0], weights_only=True)
    assert stored["heldout_accuracy"] == classifier.heldout_accuracy

    def no_training(*args, **kwargs):
        raise AssertionError("the cached classifier was retrained")

    monkeypatch.setattr(digit_classifier_module, "train_digit_classifier", no_training)
    again = load_or_train_digit_classifier(cache_dir, QUICK)
    for name, value in classifier.state_dict().items():
        assert torch.equal(value, again.state_dict()[name]), name


def test_training_is_deterministic_per_seed_and_leaves_the_global_rng_alone():
    state = torch.get_rng_state()
    first, _ = train_digit_classifier(DigitClassifierTraining(epochs=1, seed=3))
    assert torch.equal(torch.get_rng_state(), state)
    second, _ = train_digit_classifier(DigitClassifierTraining(epochs=1, seed=3))
    other, _ = train_digit_classifier(DigitClassifierTraining(epochs=1, seed=4))
    assert torch.equal(first.head.weight, second.head.weight)
    assert not torch.equal(first.head.weight, other.head.weight)


def test_other_settings_get_their_own_cache_file(tmp_path):
    load_or_train_digit_classifier(tmp_path, DigitClassifierTraining(epochs=1, seed=0))
    load_or_train_digit_classifier(tmp_path, DigitClassifierTraining(epochs=1, seed=1))
    assert len(list(tmp_path.glob("*.pt"))) == 2


def test_a_failed_write_leaves_no_cache_file(tmp_path, monkeypatch):
    def failing_save(obj, file):
        file.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        load_or_train_digit_classifier(tmp_path, DigitClassifierTraining(epochs=1))
    assert list(tmp_path.iterdir()) == []


def test_a_foreign_cache_file_is_refused(tmp_path):
    training = DigitClassifierTraining(epochs=1)
    path = digit_classifier_module._cache_path(tmp_path, training)
    torch.save({"weights": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="not a digit classifier cache"):
        load_or_train_digit_classifier(tmp_path, training)


@pytest.mark.parametrize("field, value", [("epochs", 0), ("batch_size", 1.5), ("learning_rate", 0.0),
                                          ("heldout_fraction", 1.0)])
def test_bad_training_settings_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        DigitClassifierTraining(**{field: value})


@pytest.mark.slow
def test_default_classifier_is_accurate_and_its_reward_near_binary(tmp_path, digits):
    classifier = load_or_train_digit_classifier(tmp_path)
    assert classifier.heldout_accuracy >= 0.97
    reward = DigitCorrectnessReward(classifier).score(digits.images, digits.labels)
    assert ((reward > 0.9) | (reward < 0.1)).float().mean() > 0.95


# ----------------------------------------------------------------- correctness reward

def correctness_td(images, labels):
    return TensorDict(sample=images, label=labels, batch_size=labels.shape)


def test_correctness_is_the_classifiers_probability_of_the_prompt(classifier, digits):
    images, labels = digits.images[:12].reshape(3, 4, 1, 8, 8), torch.randint(0, 10, (3, 4))
    reward = DigitCorrectnessReward(classifier)(correctness_td(images, labels))["reward"]
    with torch.no_grad():
        logits = classifier(images.reshape(12, 1, 8, 8)).double()
    for row, (logit, label) in enumerate(zip(logits, labels.reshape(-1).tolist())):
        expected = math.exp(logit[label]) / logit.exp().sum().item()
        assert reward.reshape(-1)[row].item() == pytest.approx(expected, rel=1e-5)


def test_correctness_over_all_prompts_sums_to_one_and_is_deterministic(classifier):
    images = torch.rand(5, 1, 8, 8) * 2 - 1
    reward = DigitCorrectnessReward(classifier)
    per_label = torch.stack([reward.score(images, torch.full((5,), label)) for label in range(10)])
    assert ((per_label >= 0) & (per_label <= 1)).all()
    torch.testing.assert_close(per_label.sum(0), torch.ones(5))
    assert torch.equal(reward.score(images, torch.zeros(5, dtype=torch.long)), per_label[0])


def test_correctness_rewards_the_true_digit_far_above_others(classifier, digits):
    reward = DigitCorrectnessReward(classifier)
    right = reward.score(digits.images, digits.labels)
    wrong = reward.score(digits.images, (digits.labels + 1) % 10)
    assert right.mean() > 0.85 and wrong.mean() < 0.05


def test_correctness_features_are_the_classifiers(classifier, digits):
    features = DigitCorrectnessReward(classifier).features(digits.images[:4])
    torch.testing.assert_close(features, classifier.features(digits.images[:4]))
    assert features.shape == (4, classifier.feature_dim) and not features.requires_grad


def test_correctness_reads_configured_keys(classifier, digits):
    reward = DigitCorrectnessReward(classifier, sample_key=("trajectories", "sample"), label_key="prompt",
                                    out_key=("trajectories", "task_reward"))
    td = TensorDict({("trajectories", "sample"): digits.images[:3], "prompt": digits.labels[:3]}, [3])
    reward(td)
    torch.testing.assert_close(td["trajectories", "task_reward"], reward.score(digits.images[:3], digits.labels[:3]))
    assert reward.in_keys == [("trajectories", "sample"), "prompt"]


def test_correctness_bad_input_is_named(classifier):
    reward = DigitCorrectnessReward(classifier)
    images = torch.zeros(3, 1, 8, 8)
    with pytest.raises(KeyError, match="label"):
        reward(TensorDict(sample=images, batch_size=[3]))
    with pytest.raises(KeyError, match="sample"):
        reward(TensorDict(label=torch.zeros(3, dtype=torch.long), batch_size=[3]))
    with pytest.raises(ValueError, match=r"'sample'.*\(3, 1, 4, 4\)"):
        reward(correctness_td(torch.zeros(3, 1, 4, 4), torch.zeros(3, dtype=torch.long)))
    with pytest.raises(TypeError, match="integer.*float32"):
        reward.score(images, torch.zeros(3))
    with pytest.raises(ValueError, match="label 10"):
        reward.score(images, torch.tensor([0, 10, 2]))
    with pytest.raises(ValueError, match=r"\(2,\).*\(3,\)"):
        reward.score(images, torch.zeros(2, dtype=torch.long))
    with pytest.raises(TypeError, match="DigitClassifier"):
        DigitCorrectnessReward(torch.nn.Linear(64, 10))


# ----------------------------------------------------------------- stroke reward

def test_stroke_thickness_closed_forms():
    reward = StrokeReward("thickness", temperature=0.5)
    half = torch.full((1, 8, 8), -1.0)
    half[..., :4] = 1.0
    images = torch.stack([torch.full((1, 8, 8), -1.0), torch.full((1, 8, 8), 1.0), half])
    sigmoid = lambda v: 1 / (1 + math.exp(-v))  # noqa: E731
    expected = [sigmoid(-2.0), sigmoid(2.0), (sigmoid(-2.0) + sigmoid(2.0)) / 2]
    assert reward.score(images).tolist() == pytest.approx(expected, rel=1e-6)


def test_stroke_contrast_closed_forms():
    reward = StrokeReward("contrast", temperature=0.25)
    images = torch.stack([torch.zeros(1, 8, 8), torch.full((1, 8, 8), 1.0), torch.full((1, 8, 8), -1.0)])
    assert reward.score(images).tolist() == pytest.approx([0.0, math.tanh(2.0) ** 2, math.tanh(2.0) ** 2], abs=1e-6)


def test_thicker_strokes_score_higher(digits):
    images = digits.images[:50]
    dilated = torch.nn.functional.max_pool2d(images, 3, stride=1, padding=1)  # every stroke one pixel wider
    reward = StrokeReward("thickness")
    assert (reward.score(dilated) > reward.score(images)).all()


def test_stroke_reward_is_per_image_in_range_and_deterministic():
    images = torch.randn(4, 3, 1, 8, 8) * 2
    for statistic in ("thickness", "contrast"):
        reward = StrokeReward(statistic)
        scores = reward(TensorDict(sample=images, batch_size=[4, 3]))["reward"]
        assert scores.shape == (4, 3) and ((scores >= 0) & (scores <= 1)).all()
        torch.testing.assert_close(scores[2, 1], reward.score(images[2, 1]))
        assert torch.equal(scores, reward.score(images))


def test_stroke_reward_bad_settings():
    with pytest.raises(ValueError, match="statistic.*'width'"):
        StrokeReward("width")
    with pytest.raises(ValueError, match="temperature"):
        StrokeReward(temperature=0.0)


# ----------------------------------------------------------------- scheduled mix

def two_strokes(total_iterations=11, **kwargs):
    return ScheduledRewardMix([StrokeReward("thickness", out_key="thickness"), StrokeReward("contrast", out_key="contrast")],
                              total_iterations=total_iterations, **kwargs)


def test_mix_weights_move_linearly_from_three_to_one_to_one_to_three():
    mix = two_strokes(total_iterations=11)
    for iteration in range(13):
        mix.set_iteration(iteration)
        progress = min(iteration / 10, 1.0)
        raw = [3 * (1 - progress) + 1 * progress, 1 * (1 - progress) + 3 * progress]
        assert mix.weights().tolist() == pytest.approx([w / sum(raw) for w in raw])
    mix.set_iteration(0)
    assert mix.weights().tolist() == [0.75, 0.25]
    mix.set_iteration(10)
    assert mix.weights().tolist() == [0.25, 0.75]


def test_mix_is_the_weighted_sum_of_its_components(digits):
    mix = two_strokes(total_iterations=5)
    mix.set_iteration(1)
    td = mix(TensorDict(sample=digits.images[:6], batch_size=[6]))
    thickness, contrast = StrokeReward("thickness").score(digits.images[:6]), StrokeReward("contrast").score(digits.images[:6])
    torch.testing.assert_close(td["reward"], 0.625 * thickness + 0.375 * contrast)
    torch.testing.assert_close(td["thickness"], thickness)
    assert mix.in_keys == ["sample"] and mix.out_keys == ["reward", "thickness", "contrast"]


def test_mix_of_correctness_and_stroke_reads_both_keys(classifier, digits):
    mix = ScheduledRewardMix([DigitCorrectnessReward(classifier, out_key="task"), StrokeReward(out_key="stroke")],
                             total_iterations=3)
    td = mix(correctness_td(digits.images[:4], digits.labels[:4]))
    torch.testing.assert_close(td["reward"], 0.75 * td["task"] + 0.25 * td["stroke"])
    assert mix.in_keys == ["sample", "label"]


def test_a_one_iteration_schedule_uses_the_end_weights():
    assert two_strokes(total_iterations=1).weights().tolist() == [0.25, 0.75]


def test_mix_bad_input_is_named():
    with pytest.raises(ValueError, match="out_keys"):
        ScheduledRewardMix([StrokeReward(out_key="a"), StrokeReward(out_key="a")], total_iterations=3)
    with pytest.raises(ValueError, match="out_keys"):
        ScheduledRewardMix([StrokeReward(out_key="reward"), StrokeReward(out_key="b")], total_iterations=3)
    with pytest.raises(ValueError, match="start_weights.*one weight per reward"):
        two_strokes(start_weights=(1.0,))
    with pytest.raises(ValueError, match="end_weights.*>= 0"):
        two_strokes(end_weights=(1.0, -1.0))
    with pytest.raises(ValueError, match="total_iterations"):
        two_strokes(total_iterations=0)
    with pytest.raises(ValueError, match="iteration"):
        two_strokes().set_iteration(-1)
    with pytest.raises(TypeError, match="TensorDictModules"):
        ScheduledRewardMix([lambda td: td], total_iterations=3)
