"""The paper's experiments and the benchmark's own (each one command writing JSON plus PNG/Markdown):

- ``python -m benchmarks.experiments.table1``: the paper's Table 1 (exp1, exp2; Demons, level-set, fluid)
- ``python -m benchmarks.experiments.speed_accuracy``: runtime against ε_abs over a parameter grid, Pareto front
- ``python -m benchmarks.experiments.stability``: load and noise ladders, failure magnitude per method

They score locally on bundles through solver.scoring (the CI gate goes over HTTP instead).
"""
