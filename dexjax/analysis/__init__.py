"""dexjax.analysis: open results folders, read their tables as pandas DataFrames joined with
configs, summarise with bootstrap confidence intervals, and draw the studies' figures.

    from dexjax import schema as S
    from dexjax.analysis import load_results, aggregate
    res = load_results("results/quickstart")
    episodes = res.table(S.EPISODES_TABLE.name)  # every run's tables/episodes.csv, one DataFrame
    aggregate(episodes, (S.HEAD, S.NOISE), S.FINAL_DIST)

Every table and column is named in ``dexjax.schema`` (with its unit). Plotting lives in
``dexjax.analysis.plots`` (matplotlib), a noise-robustness study's figures and tables in
``dexjax.analysis.study_view``; the VAE latent helpers in ``dexjax.analysis.latent``. None is
imported here.
"""

from dexjax.analysis.results import (
    Results,
    Run,
    flatten_config,
    load_results,
    read_table,
    require,
    results_folder,
)
from dexjax.analysis.stats import aggregate
from dexjax.stats import bootstrap_interval, relative_reduction

__all__ = [
    "Results",
    "Run",
    "aggregate",
    "bootstrap_interval",
    "flatten_config",
    "load_results",
    "read_table",
    "relative_reduction",
    "require",
    "results_folder",
]
