"""``fml bench theorem1``: Theorem 1's rates measured exactly on finite MDPs.

``plan`` (the experiment grid, as data, and its cells) <- ``cells`` (running and storing them)
<- ``analysis`` (round averages, slopes, intervals, the bound's constants, sweet spots) <-
``report`` (docs/theorem1.md and its plots) <- ``cli``. Imports only run in that direction.
"""
