"""ATHENA influence engine (paper Sec. 3-4, App. A): Eq. 5 features, RTA (Eq. 6), Eq. 2, MII.

Entry point: ``athena_ros.influence.pipeline.compute_influence``; see the submodules.
"""
