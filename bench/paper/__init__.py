"""``fml bench paper``: the paper's evaluation as resumable cells, in tiers.

``tiers`` (what a tier runs, as data, and the cells of each experiment) <- ``cells`` (running and
storing cells) <- ``cost`` (the dry run's cost model) <- ``report`` (tables, figures, claims)
<- ``cli``. Imports only run in that direction.
"""
