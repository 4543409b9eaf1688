"""What a run learned: the skill space, codebook usage, reconstruction per task, figures."""

from skillquest.analysis.skills import analyze, analyze_run

__all__ = ["analyze", "analyze_run"]
