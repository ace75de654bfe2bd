"""Experiments as data and their stages: recipes (``configs/*.toml``), the ablation tables
(``configs/ablation/*.toml``) and the train -> extract -> evaluate stages that ``casa train``,
``casa demo``, ``casa ablate`` and the benchmarks share.

Nothing is imported here (``import casa_plugin.experiments`` stays light).
"""
