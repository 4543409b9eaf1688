"""Multi-run recipes: each module trains, evaluates and reports one of the paper's
experiments (or ours) by calling train / evaluate / analysis."""
