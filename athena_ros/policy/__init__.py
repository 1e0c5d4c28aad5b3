"""Flow-matching action-chunk policy (paper App. A.1), training, sampling, evaluation.

A small pi0-style action expert over state observations. Import from the submodules
(``config``, ``model``, ``flow``, ``data``, ``checkpoint``, ``train``, ``rollout``, ``adapter``);
this package module stays free of torch so the CLI starts fast.
"""
