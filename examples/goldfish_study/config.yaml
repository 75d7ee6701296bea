# The paper's Goldfish study, quick version: the library preset goldfish_study_quick (gats_rl/configs/),
# where every value and its source (paper, authors' notebook) is commented. `study.seeds=5 study.steps=2100000`
# (or `defaults: [goldfish_study]`) is the full study.
defaults: [goldfish_study_quick]
out_dir: runs/goldfish_study_example
