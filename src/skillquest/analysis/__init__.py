"""What a run learned: the skill space, codebook usage and reconstruction per task
(`skills`), training curves and success per task (`curves`), figures (`figures`).

The modules are imported one by one (`skillquest.analysis.skills`), so that plotting curves
does not load torch.
"""
