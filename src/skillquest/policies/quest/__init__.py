"""QueST: skill tokenizer + skill prior."""

from skillquest.policies.quest.config import PRESETS, QuestConfig, quest_config
from skillquest.policies.quest.modeling import QuestPolicy
from skillquest.policies.quest.prior import SkillPrior

__all__ = ["PRESETS", "QuestConfig", "QuestPolicy", "SkillPrior", "quest_config"]
