"""Image augmentation of training batches (the authors' config/algo/aug/image.yaml)."""

import numpy as np
import torch

from skillquest.data.augmentation import ImageAugmentation, camera_keys


def images(b: int, h: int = 1, size: int = 16) -> torch.Tensor:
    return torch.randint(0, 256, (b, h, 3, size, size), dtype=torch.uint8)


def shifts_of(original: torch.Tensor, shifted: torch.Tensor, pad: int = 2) -> set:
    """The (dy, dx) per sample for which `shifted` is a crop of the edge-padded original."""
    padded = torch.nn.functional.pad(original, (pad,) * 4, mode="replicate")
    size = original.shape[-1]
    found = set()
    for i in range(len(original)):
        for dy in range(2 * pad + 1):
            for dx in range(2 * pad + 1):
                crop = padded[i, :, dy : dy + size, dx : dx + size]
                if torch.allclose(crop, shifted[i], atol=1e-6):
                    found.add((dy - pad, dx - pad))
                    break
            else:
                continue
            break
        else:
            raise AssertionError(f"sample {i} is not a shift of at most {pad} px")
    return found


def test_translation_is_a_shift_of_at_most_two_pixels_each_way():
    torch.manual_seed(0)
    x = images(64, h=2).float() / 255
    out = ImageAugmentation(["cam"], jitter=0.0, epsilon=0.0).images(x)
    assert out.shape == x.shape
    found = shifts_of(x.flatten(1, 2), out.flatten(1, 2))  # both frames of a sample: one shift
    assert len(found) > 10 and max(max(abs(a), abs(b)) for a, b in found) == 2


def test_colour_jitter_changes_the_batch_alike_and_leaves_an_epsilon_share():
    torch.manual_seed(0)
    x = images(2000, size=4).float() / 255
    aug = ImageAugmentation(["cam"], translation=0)
    out = aug.images(x)
    untouched = (out - x).flatten(1).abs().amax(1) < 1e-6
    assert abs(untouched.float().mean().item() - 0.1) < 0.03  # epsilon = 0.1
    assert (out[~untouched] - x[~untouched]).abs().mean() > 0.02  # the colours did change
    # One jitter for the whole batch: a pixel value maps to the same value in every
    # jittered sample.
    same = torch.full((200, 1, 3, 4, 4), 0.5)
    same[:, :, 0] = 0.2
    out = aug.images(same)
    jittered = (out - same).flatten(1).abs().amax(1) > 1e-6
    assert torch.allclose(out[jittered], out[jittered][:1].expand_as(out[jittered]))


def test_augmentation_is_deterministic_under_a_seed_and_keeps_other_keys():
    x = {"obs": {"cam": images(8), "state": torch.randn(8, 1, 5)}, "actions": torch.zeros(8)}
    aug = ImageAugmentation(camera_keys({"cam": (3, 16, 16), "state": (5,)}))
    torch.manual_seed(3)
    a = aug(x)
    torch.manual_seed(3)
    b = aug(x)
    torch.testing.assert_close(a["obs"]["cam"], b["obs"]["cam"])
    assert a["obs"]["cam"].dtype == torch.float32 and a["obs"]["cam"].min() >= 0
    assert a["obs"]["cam"].max() <= 1 and a["obs"]["state"] is x["obs"]["state"]
    assert x["obs"]["cam"].dtype == torch.uint8  # the input batch is left as it was


def test_the_trainer_augments_training_batches_only(tmp_path):
    from conftest import tiny_policy

    from skillquest.train import TrainConfig, Trainer

    shapes = {"cam": (3, 16, 16)}
    policy = tiny_policy(obs_shapes=shapes, stage="prior")

    class Images:
        def __len__(self):
            return 8

        def fingerprint(self):
            return "images"

        def batch(self, index):
            torch.manual_seed(0)
            from conftest import batch_for

            return batch_for(policy, len(index))

    seen = []
    forward = policy.forward
    policy.forward = lambda batch: seen.append(batch["obs"]["cam"]) or forward(batch)
    for augmentation in (True, False):
        config = TrainConfig(steps=1, batch_size=4, augmentation=augmentation)
        Trainer(policy, Images(), config, tmp_path / str(augmentation)).run()
    raw = Images().batch(torch.arange(4))["obs"]["cam"]
    assert seen[0].dtype == torch.float32 and not torch.equal(seen[0], raw.float() / 255)
    assert torch.equal(seen[1], raw)  # switched off: the images as stored
    seen.clear()
    policy.eval()
    policy.predict_action_chunk(Images().batch(torch.arange(2)))  # inference: never augmented
    assert not seen


def test_a_stage_that_does_not_observe_is_not_augmented(tmp_path):
    from conftest import tiny_policy

    from skillquest.data.dataset import DemoDataset
    from skillquest.train import TrainConfig, Trainer

    shapes = {"cam": (3, 16, 16)}
    episodes = [("t", np.zeros((40, 3), np.float32), {"cam": np.zeros((40, 3, 16, 16), np.uint8)})]
    data = DemoDataset.from_episodes(episodes, ["cam"], {"t": 0})
    config = TrainConfig(steps=1, batch_size=4)
    for obs_conditioned, stage, augmented in (
        (False, "tokenizer", False),  # actions only: the images are not even looked at
        (False, "prior", True),
        (True, "tokenizer", True),  # the decoder sees observations: augment
    ):
        tokenizer = {"obs_conditioned_decoder": obs_conditioned}
        policy = tiny_policy(obs_shapes=shapes, stage=stage, tokenizer=tokenizer)
        trainer = Trainer(policy, data, config, tmp_path / f"{stage}{obs_conditioned}")
        assert (trainer.augmentation is not None) == augmented
