"""The paper's ML45 results per task, copied from its appendix tables ("MetaWorld 5-shot IL
success rates across 5 unseen tasks", "MetaWorld multitask IL success rates across 45
tasks"; MetaWorld v2, corner camera, 5 seeds; the multitask table's fractions as %). Task
names drop "-v2". Their means are the numbers issue 13 quotes from the paper's Figure 3
(QueST 91.7 / 71.9, ACT 91.7 / 70.8, ...), whose image the paper's source here lacks; the
5-shot table also has ResNet-T (54.0), which the figure leaves out.
"""

# 5-shot: mean and standard error over the paper's 5 seeds, %.
_FEWSHOT_TABLE = """
task                resnet_t         act   diffusion       prise       vqbet       quest
box-close          63.2  5.2   67.2  5.2   68.0  1.6   60.8  6.6   75.3  9.6   84.0  7.3
disassemble        68.8  2.0   83.2  3.2   81.3  3.8   74.1  7.3   92.7  1.9   76.4 26.0
hand-insert        37.2  4.1   53.2  3.7   39.3  1.9   60.0  5.0   48.0  6.5   49.6  6.4
pick-place-wall    42.8  3.7   74.4  6.9   70.7  5.2   71.7  5.7   65.3  1.9   76.8 11.4
stick-pull         58.0  8.8   76.0  3.6   71.3  1.9   67.5  5.6   62.0 11.4   72.8 11.1
"""

# Multitask: success %.
_MULTITASK_TABLE = """
task                        resnet_t       act diffusion     vqbet     quest
assembly                          73        97        88        82       100
basketball                        76        80        78        82        68
bin-picking                       89       100        96        20        94
button-press-topdown             100       100       100       100       100
button-press-topdown-wall        100       100       100       100       100
button-press                     100       100       100       100       100
button-press-wall                100       100        98        98        98
coffee-button                    100       100       100       100       100
coffee-pull                       90        92        96        82        98
coffee-push                       89        96        86        94        90
dial-turn                         98        99       100       100       100
door-close                       100       100       100       100       100
door-lock                        100        99       100       100       100
door-open                         96        95        96        94        94
door-unlock                      100       100       100       100       100
drawer-close                     100       100       100       100       100
drawer-open                      100       100       100       100       100
faucet-close                     100       100       100       100       100
faucet-open                      100       100       100       100       100
hammer                            95       100        98       100        94
handle-press-side                100       100       100       100       100
handle-press                     100       100       100       100       100
handle-pull-side                  69        94        78        74        98
handle-pull                      100       100       100       100       100
lever-pull                        94        93        84        80        92
peg-insert-side                   81        94        90        76        86
peg-unplug-side                   88        91        88        92        90
pick-out-of-hole                  62        89        74        34        76
pick-place                        67        71        76        74        78
plate-slide-back-side            100       100       100       100       100
plate-slide-back                 100       100       100       100       100
plate-slide-side                  98       100        98        98       100
plate-slide                      100       100       100       100       100
push-back                         72        64        76        64        80
push                              84        90        84        76        92
push-wall                         92        98        94        94       100
reach                             39        37        32        28        36
reach-wall                        49        47        52        36        42
shelf-place                       65        85        66        76        88
soccer                            42        25        42        36        52
stick-push                        75       100        96        94        96
sweep-into                        90        92        88        90        84
sweep                             98       100        98       100       100
window-close                     100       100       100       100       100
window-open                      100       100       100       100       100
"""


def _parse(table: str) -> dict[str, dict[str, list[float]]]:
    """Task -> policy -> that policy's cells (one number, or mean and standard error)."""
    header, *rows = table.strip().splitlines()
    policies = header.split()[1:]
    out = {}
    for row in rows:
        task, *cells = row.split()
        width = len(cells) // len(policies)
        values = [float(c) for c in cells]
        out[task] = {p: values[i * width : (i + 1) * width] for i, p in enumerate(policies)}
    return out


FEWSHOT = {
    task: {p: (v[0], v[1]) for p, v in row.items()} for task, row in _parse(_FEWSHOT_TABLE).items()
}
MULTITASK = {
    task: {p: v[0] for p, v in row.items()} for task, row in _parse(_MULTITASK_TABLE).items()
}


def means() -> dict[str, tuple[float | None, float | None]]:
    """Policy -> (multitask %, 5-shot %), each the mean over its table's tasks to one decimal.

    PRISE has only the 5-shot table (the paper takes it from the PRISE paper)."""
    out: dict[str, tuple[float | None, float | None]] = {}
    for p in next(iter(FEWSHOT.values())):
        multi = [row[p] for row in MULTITASK.values() if p in row]
        few = [row[p][0] for row in FEWSHOT.values()]
        out[p] = (
            round(sum(multi) / len(multi), 1) if multi else None,
            round(sum(few) / len(few), 1),
        )
    return out
