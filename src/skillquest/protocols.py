"""The paper's experiments as named protocols: plain data, each value with its source.

A protocol fixes what makes a number comparable with the paper's: observations and camera,
which demonstrations are collected and kept, the preset, epochs and batch size per training
stage and policy, the optimizer, image augmentation, the few-shot decoder-loss weight and
demos, the checkpoints kept, how a run is reported and how many episodes per task.
`skillquest collect/train/finetune/eval --protocol NAME` starts from one; any explicit
option overrides it and the override is recorded in the run's config.json.

Sources are cited per value: "paper §…" is ../shared/paper (the NeurIPS 2024 text), other
paths are files of the authors' repository (pairlab/QueST). Where the two disagree the
protocol follows the paper and `sources` says what the authors' file has.

A leaf module: it imports nothing of ours, so the CLI can list protocols instantly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

Report = Literal["final", "best_checkpoint"]


@dataclass(frozen=True)
class StagePlan:
    epochs: int
    batch_size: int = 128


@dataclass(frozen=True)
class Protocol:
    name: str
    summary: str
    suite: str  # metaworld | libero_90 | libero_10
    tasks: str  # a task set of the suite: ml45, ml45-test, all
    obs_keys: tuple[str, ...]
    # policy -> stage -> epochs and batch size (QueST: tokenizer, prior; few-shot: finetune)
    training: MappingProxyType[str, MappingProxyType[str, StagePlan]]
    episodes: int  # evaluation episodes per task
    report: Report = "final"
    image_size: int = 128
    preset: str = "paper"
    # Demonstrations. MetaWorld's are collected (collect_demos rollouts per task at `noise`,
    # failed ones kept unless successful_only); `demos` / `demo_indices` pick those trained on.
    collect_demos: int | None = None
    noise: float | None = None
    successful_only: bool = False
    demos: int | None = None
    demo_indices: tuple[int, ...] | None = None
    # Optimizer (AdamW, cosine to min_lr) and the rest of a training stage.
    lr: float = 1e-4
    weight_decay: float = 1e-4
    min_lr: float = 1e-5
    grad_clip: float = 100.0
    warmup_steps: int = 0
    augmentation: bool = True  # colour jitter + random shift of camera images, training only
    num_checkpoints: int | None = None  # evenly spaced, all kept (few-shot reporting)
    # Few-shot: the protocol whose run is fine-tuned, and QueST's decoder-loss weight.
    pretrained: str | None = None
    decoder_loss_weight: float | None = None
    sources: MappingProxyType[str, str] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def few_shot(self) -> bool:
        return self.pretrained is not None

    def stages(self, policy: str) -> dict[str, StagePlan]:
        if policy not in self.training:
            raise ValueError(
                f"protocol {self.name!r} has no training plan for policy {policy!r} "
                f"(it has {sorted(self.training)})"
            )
        return dict(self.training[policy])


def _plans(
    tokenizer: StagePlan, prior: StagePlan, baseline: StagePlan, **per_policy: StagePlan
) -> MappingProxyType[str, MappingProxyType[str, StagePlan]]:
    """Multitask training plans: QueST's two stages, VQ-BeT's (its residual VQ trains like an
    autoencoder stage, its GPT like a policy), one stage for the others."""
    plans = {
        "quest": {"tokenizer": tokenizer, "prior": prior},
        "vqbet": {"vq": StagePlan(tokenizer.epochs, 128), "gpt": baseline},
        **{p: {"train": per_policy.get(p, baseline)} for p in ("resnet_t", "act", "diffusion")},
    }
    return MappingProxyType({k: MappingProxyType(v) for k, v in plans.items()})


def _few_shot_plans() -> MappingProxyType[str, MappingProxyType[str, StagePlan]]:
    """Paper appendix (few-shot evaluation protocol): 100 epochs for QueST, ResNet-T and
    VQ-BeT, 200 for ACT and Diffusion Policy."""
    plans = {
        "quest": {"finetune": StagePlan(100)},
        "vqbet": {"gpt": StagePlan(100)},
        "resnet_t": {"train": StagePlan(100)},
        "act": {"train": StagePlan(200)},
        "diffusion": {"train": StagePlan(200)},
    }
    return MappingProxyType({k: MappingProxyType(v) for k, v in plans.items()})


_SHARED_SOURCES = {
    "lr, weight_decay, min_lr": "config/algo/quest.yaml (lr 1e-4, wd 1e-4); config/algo/"
    "base.yaml (AdamW, CosineAnnealingLR eta_min 1e-5)",
    "grad_clip": "config/train_base.yaml (training.grad_clip 100)",
    "augmentation": "config/algo/base.yaml -> config/algo/aug/image.yaml (colour jitter 0.3, "
    "eps 0.1; translation 4), applied in quest/algos/base.py preprocess_input(train_mode)",
    "batch_size": "config/train_base.yaml (128); config/train_autoencoder.yaml (256 for the "
    "autoencoder stage); scripts/bet/autoencoder.sh (VQ-BeT's VQ: 128)",
    "preset": "paper appendix, Tables of stage-1 and stage-2 hyperparameters",
}

_METAWORLD_SOURCES = {
    **_SHARED_SOURCES,
    "obs_keys": "config/task/metaworld_base.yaml (corner_rgb 128x128 + robot_states 8-d); "
    "corner_rgb is corner2 moved to (0.75, 0.075, 0.7) and flipped vertically "
    "(quest/utils/metaworld_utils.py), which is MetaWorld v3's corner4 flipped: "
    "tests/test_metaworld_cameras.py renders both",
    "tasks": "quest/utils/metaworld_utils.py classes['ML45_PRISE']",
    "collect_demos, noise, successful_only": "config/task/metaworld_ml45_prise.yaml "
    "(demos_per_env 100), config/task/metaworld_base.yaml (demo_noise 0.2); "
    "scripts/generate_metaworld_dataset.py keeps every rollout, failed ones included",
    "episodes": "paper §4 multitask: 50 rollouts per MetaWorld task",
}

_METAWORLD_TRAINING_SOURCE = (
    "config/train_autoencoder.yaml (comment: 200 epochs for MetaWorld); config/train_prior."
    "yaml (comment: 100 on MetaWorld for all algos)"
)

_FEW_SHOT_SOURCES = {
    "training": "paper appendix, few-shot evaluation protocol (QueST, ResNet-T, VQ-BeT 100 "
    "epochs; ACT, Diffusion Policy 200). The authors' config/train_fewshot.yaml has 200 for "
    "MetaWorld and 100 for LIBERO for every policy",
}

_LIBERO_SOURCES = {
    **_SHARED_SOURCES,
    "obs_keys": "config/task/libero_base.yaml (agentview_rgb, eye_in_hand_rgb 128x128; "
    "joint_states, ee_pos, gripper_states); CLIP instruction embedding",
    "episodes": "paper §4 multitask: 40 rollouts per LIBERO task (the authors' "
    "config/task/libero_90.yaml has 50)",
    "training": "config/train_autoencoder.yaml (100 for LIBERO); config/train_prior.yaml "
    "(comment: on LIBERO 20 for QueST, 100 for other algos); scripts/dp/main.sh (200)",
}


def _metaworld(name: str, summary: str, obs_keys: tuple[str, ...], **fields) -> Protocol:
    return Protocol(
        name=name,
        summary=summary,
        suite="metaworld",
        obs_keys=obs_keys,
        episodes=50,
        collect_demos=100,
        noise=0.2,
        successful_only=False,
        **fields,
    )


def _libero(name: str, summary: str, suite: str, **fields) -> Protocol:
    fields.setdefault("sources", MappingProxyType(_LIBERO_SOURCES))
    return Protocol(
        name=name,
        summary=summary,
        suite=suite,
        tasks="all",
        # config/task/libero_base.yaml
        obs_keys=("agentview_rgb", "eye_in_hand_rgb", "joint_states", "ee_pos", "gripper_states"),
        episodes=40,
        **fields,
    )


_LIBERO_MULTITASK = _plans(
    StagePlan(100, 256), StagePlan(20), StagePlan(100), diffusion=StagePlan(200)
)
_MW_MULTITASK = {
    "tasks": "ml45",
    "training": _plans(StagePlan(200, 256), StagePlan(100), StagePlan(100)),
}
_MW_FEW_SHOT = {
    "tasks": "ml45-test",
    "training": _few_shot_plans(),
    "demos": 5,  # config/task/metaworld_ml45_prise_fewshot.yaml: demos_per_env 5
    "num_checkpoints": 10,
    "report": "best_checkpoint",
    "decoder_loss_weight": 0.0,
}
_MW_FEW_SHOT_SOURCES = {
    **_METAWORLD_SOURCES,
    **_FEW_SHOT_SOURCES,
    "demos": "config/task/metaworld_ml45_prise_fewshot.yaml (demos_per_env 5: the first 5)",
    "decoder_loss_weight": "the authors' README: algo.l1_loss_scale=0 for MetaWorld few-shot",
    "num_checkpoints, report": "paper appendix: 10 evenly spaced checkpoints, 50 initial "
    "states each, the best checkpoint reported",
}
IMAGES = ("corner4_rgb", "robot_state")  # the authors' corner_rgb + robot_states
STATE = ("obs_gt", "robot_state")  # the CPU variant: the privileged 39-d state instead

PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        _metaworld(
            "metaworld-ml45",
            "the paper's MetaWorld multitask: 45 ML45 tasks, corner camera + robot state",
            IMAGES,
            **_MW_MULTITASK,
            sources=MappingProxyType(
                {**_METAWORLD_SOURCES, "training": _METAWORLD_TRAINING_SOURCE}
            ),
        ),
        _metaworld(
            "metaworld-ml45-5shot",
            "the paper's MetaWorld 5-shot: the 5 held-out ML45 tasks, from metaworld-ml45",
            IMAGES,
            **_MW_FEW_SHOT,
            pretrained="metaworld-ml45",
            sources=MappingProxyType(_MW_FEW_SHOT_SOURCES),
        ),
        _metaworld(
            "metaworld-ml45-state",
            "CPU variant of metaworld-ml45, not the paper's: 39-d state instead of the camera",
            STATE,
            **_MW_MULTITASK,
            sources=MappingProxyType(
                {
                    **_METAWORLD_SOURCES,
                    "training": _METAWORLD_TRAINING_SOURCE,
                    "obs_keys": "ours: the state replaces the camera so that CPUs can train it",
                }
            ),
        ),
        _metaworld(
            "metaworld-ml45-state-5shot",
            "CPU variant of metaworld-ml45-5shot, not the paper's: 39-d state observations",
            STATE,
            **_MW_FEW_SHOT,
            pretrained="metaworld-ml45-state",
            sources=MappingProxyType(
                {**_MW_FEW_SHOT_SOURCES, "obs_keys": "ours: the state replaces the camera"}
            ),
        ),
        _libero(
            "libero-90",
            "the paper's LIBERO-90 multitask: 90 tasks, 50 human demos each",
            "libero_90",
            training=_LIBERO_MULTITASK,
        ),
        _libero(
            "libero-long",
            "the paper's LIBERO-LONG multitask: 10 long-horizon tasks",
            "libero_10",
            training=_LIBERO_MULTITASK,
        ),
        _libero(
            "libero-long-5shot",
            "the paper's LIBERO-LONG 5-shot: fine-tuned from libero-90",
            "libero_10",
            training=_few_shot_plans(),
            # np.linspace(0, 49, 5, dtype=int): quest/utils/libero_utils.py build_dataset
            demo_indices=(0, 12, 24, 36, 49),
            pretrained="libero-90",
            decoder_loss_weight=10.0,
            sources=MappingProxyType(
                {
                    **_LIBERO_SOURCES,
                    **_FEW_SHOT_SOURCES,
                    "demo_indices": "quest/utils/libero_utils.py: np.linspace(0, 49, 5, "
                    "dtype=int) -> demos 0, 12, 24, 36, 49",
                    "decoder_loss_weight": "the authors' README and scripts/quest/finetune.sh: "
                    "algo.l1_loss_scale=10",
                    "report": "paper appendix: for LIBERO the final checkpoint",
                }
            ),
        ),
    )
}


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; choose one of {sorted(PROTOCOLS)}")
    return PROTOCOLS[name]
