"""Fault-injection campaigns: a TOML file of cases (initial speed x fault x trials) run as one
lockstep-simulator batch, reduced to per-trial metrics, a summary, the paper comparison and Fig. 5.

    arena campaign run campaigns/paper_fig5.toml --out out/fig5

Modules: :mod:`spec` (the file schema), :mod:`runner` (the batch), :mod:`metrics` (trials.csv,
summary.json), :mod:`analytic` (eq. (25)), :mod:`compare` (comparison.md), :mod:`fig5`
(fig5.png), :mod:`command` (the CLI).
"""
