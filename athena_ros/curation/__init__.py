"""Demo selection at a filtering ratio and the trajectory baselines of App. B.3."""
