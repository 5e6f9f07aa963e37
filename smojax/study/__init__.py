"""Studies built on the engine: a run, a sweep (plan, resume, convergence reruns), a comparison of laws, gradient tuning, design checks and the statistics of results. Never imports presentation."""
