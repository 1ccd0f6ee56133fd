"""The one statistics package of dexjax (numpy and scipy; of dexjax it imports only the schema's
column names): intervals over episodes and training seeds, paired comparisons, binomial rates.

Two levels. The episodes of one training seed share that seed's policy, so they are not
independent draws of the method: bootstrapping the episodes of all seeds pooled as independent
ignores the spread between seeds (in the studies, intervals ~3x too narrow). Every interval over
training seeds here is the two-level percentile bootstrap (``seed_bootstrap``): draw the seeds
with replacement, then the episodes within each drawn seed with replacement, and take the
statistic of the pooled resample. Its estimate is the statistic of all episodes pooled (for the
mean: the mean over every episode, which is the mean of the seed means when the seeds have equal
numbers of episodes). One seed gives the plain episode bootstrap (in distribution).

Pairs. Episode i of training seed s ran from the same cube start and noise draw for both heads and
at every noise level, so comparisons resample (seed, episode) pairs jointly with the two-level
scheme (``paired_reduction``, ``paired_difference``); a pair with a NaN member is left out and
counted (``finite_pairs``).

Rates. Success and lifted are proportions over ALL episodes of a group, a NaN episode counting as
a failure (and counted apart), with Wilson's score interval (``wilson``; not the bootstrap, which
gives 0 of 8 the interval [0, 0]).

``study_summary`` applies these to the episode rows of one study's method; ``seed_level_aggregate``
gives the aggregate table's columns per group (dexjax.evaluate.metrics.aggregate).

Two modules by concern, one import: ``intervals`` (the bootstraps, rates and pairs, on arrays)
and ``study`` (the same on episode rows); use ``from dexjax.stats import ...``.
"""

from dexjax.stats.intervals import (
    Interval,
    bootstrap_interval,
    finite_pairs,
    paired_difference,
    paired_reduction,
    rate,
    relative_reduction,
    seed_bootstrap,
    summarise,
    wilson,
)
from dexjax.stats.study import (
    STUDY_COLUMNS,
    epochs_to_accuracy,
    seed_level_aggregate,
    stability,
    study_summary,
)

__all__ = [
    "STUDY_COLUMNS",
    "Interval",
    "bootstrap_interval",
    "epochs_to_accuracy",
    "finite_pairs",
    "paired_difference",
    "paired_reduction",
    "rate",
    "relative_reduction",
    "seed_bootstrap",
    "seed_level_aggregate",
    "stability",
    "study_summary",
    "summarise",
    "wilson",
]
